"""
Kinematic references for the recognizer on held-out streams (issue #15).

How far a goal-directed motion model goes in naming the goal of a reach, given knowledge that
no recognizer has; beside the recognizer, the model-free baseline
(:mod:`ocr_nodes.core.recognition.baseline`) and the state-known recognizer
(:mod:`ocr_nodes.core.recognition.oracle`):

* :func:`onset_ceiling`: the share of library-mode frames within w s of a labelled outward
  onset, and how far the hand has moved from its onset position there. A recognizer that is
  wrong on exactly those frames and right on all others scores 1 - share.
* :func:`minjerk_path`: on outward frames, the mode whose rest-to-rest minimum-jerk path
  (Flash & Hogan 1985) from the hand at the labelled onset (an oracle of the onset), at the
  best of a grid of durations (any tempo), fits the hand's whole path since the onset best
  (least squares); on the onset frame itself (which fits every template) and on the other
  frames the baseline's answer, so that it differs from the baseline on outward frames only.

Minimum-jerk paths are the model of the generator (:mod:`ocr_nodes.core.sim.minjerk`): on its
noise-free streams the path reference is right from the second outward frame on (a test); on
real streams it is a model that did not make the data, as the arm's optimal control is one.
"""
import numpy as np

from ocr_nodes.core.sim.minjerk import min_jerk_fraction, PHASE_OUTWARD

#: durations tried by :func:`minjerk_path`, s
PATH_DURATIONS_S = tuple(np.linspace(0.3, 2.5, 45))
#: windows of :func:`onset_ceiling`, s
CEILING_WINDOWS_S = (0.1, 0.2, 0.3)


def onsets(phase, seen=None):
    """
    Per frame the first frame of its outward movement (observed, with ``seen``), else -1.

    Parameters
    ----------
    phase : numpy.ndarray of int, shape (T,)
        ``PHASE_*`` of :mod:`ocr_nodes.core.sim.minjerk` per frame.
    seen : numpy.ndarray of bool, shape (T,), optional
        Frames with an observation: the onset is then the first observed outward frame
        (and -1 until there is one).

    Returns
    -------
    numpy.ndarray of int, shape (T,)

    """
    outward = np.asarray(phase) == PHASE_OUTWARD
    seen = np.ones(outward.size, dtype=bool) if seen is None else np.asarray(seen, dtype=bool)
    out = np.full(outward.size, -1)
    onset = -1
    for k in np.flatnonzero(outward):
        if k == 0 or not outward[k - 1]:
            onset = -1
        if onset < 0 and seen[k]:
            onset = k
        out[k] = onset
    return out


def onset_ceiling(times, truth, phase, hand, windows=CEILING_WINDOWS_S):
    """
    Library-mode frames close to a labelled outward onset, and the hand's travel there.

    Parameters
    ----------
    times : numpy.ndarray, shape (T,)
        Frame times (s).
    truth : numpy.ndarray of int, shape (T,)
        Library mode per frame, negative on rest and return frames.
    phase : numpy.ndarray of int, shape (T,)
        ``PHASE_*`` per frame.
    hand : numpy.ndarray, shape (T, d)
        Hand positions (NaN rows = missing).
    windows : sequence of float
        w (s).

    Returns
    -------
    dict
        ``'%g' % w`` -> {'share': frames with 0 <= t - t_onset < w over the library-mode
        frames, 'ceiling': 1 - share, 'travel_m_median': median |hand - hand at the onset|
        on those frames (None without any)}.

    """
    onset = onsets(phase)
    moving = onset >= 0
    since = np.full(times.size, np.nan)
    travel = np.full(times.size, np.nan)
    since[moving] = times[moving] - times[onset[moving]]
    travel[moving] = np.linalg.norm(hand[moving] - hand[onset[moving]], axis=1)
    n_mode = max(int(np.count_nonzero(np.asarray(truth) >= 0)), 1)
    out = {}
    for w in windows:
        near = np.isfinite(since) & (since < w - 1e-9)
        moved = travel[near & np.isfinite(travel)]
        share = float(np.count_nonzero(near)) / n_mode
        out['%g' % w] = {'share': share, 'ceiling': 1.0 - share,
                         'travel_m_median': float(np.median(moved)) if moved.size else None}
    return out


def minjerk_path(times, hand, goals, phase, fallback, durations_s=PATH_DURATIONS_S):
    """
    Whole-path minimum-jerk templates from the labelled onset (module docstring).

    Parameters
    ----------
    times : numpy.ndarray, shape (T,)
        Frame times (s).
    hand : numpy.ndarray, shape (T, d)
        Hand positions (NaN rows = missing).
    goals : numpy.ndarray, shape (K, d)
        The modes' targets.
    phase : numpy.ndarray of int, shape (T,)
        ``PHASE_*`` per frame (the onsets: an oracle).
    fallback : numpy.ndarray of int, shape (T,)
        The answer off outward frames (the baseline's).
    durations_s : sequence of float
        Durations of the templates (s).

    Returns
    -------
    numpy.ndarray of int, shape (T,)
        Mode per frame.

    """
    goals = np.asarray(goals, dtype=float)
    durations = np.asarray(durations_s, dtype=float)[:, None]
    seen = np.all(np.isfinite(hand), axis=1)
    onset = onsets(phase, seen)
    out = np.array(fallback, dtype=int, copy=True)
    # the onset frame alone fits every template: no evidence there
    for k in np.flatnonzero((onset >= 0) & (np.arange(times.size) > onset)):
        idx = np.arange(onset[k], k + 1)
        idx = idx[seen[idx]]
        start = hand[onset[k]]
        u = np.clip((times[idx] - times[onset[k]])[None, :] / durations, 0.0, 1.0)
        s = min_jerk_fraction(u)                                           # (D, n)
        # (K, D, n, d): every mode's template at every duration
        paths = start + s[None, :, :, None] * (goals - start)[:, None, None, :]
        err = np.sum((paths - hand[idx][None, None]) ** 2, axis=(2, 3))     # (K, D)
        out[k] = int(np.argmin(err.min(axis=1)))
    return out
