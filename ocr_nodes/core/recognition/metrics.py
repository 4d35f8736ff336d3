"""
Frame-level scores of a mode recognizer against ground truth (thesis sec. 4.3).

The thesis scores the MAP mode of each frame (eq. (4.11)) against a manual segmentation:
"mode was correctly estimated 86 percent of the time", errors "almost entirely confined to
the segmentation boundaries". These functions compute that accuracy, the confusion matrix,
how many errors lie within a few frames of a true switch, and the switch-detection latency
(frames from a true switch until the MAP mode first equals the new mode).
"""
import math

import numpy as np


def accuracy(predicted, truth):
    """
    Share of frames whose predicted mode equals the true one.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame; frames with ``truth < 0`` (unlabelled) are ignored.

    Returns
    -------
    float
        Accuracy in [0, 1] (NaN when no frame is labelled).

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    labelled = truth >= 0
    if not np.any(labelled):
        return float('nan')
    return float(np.mean(predicted[labelled] == truth[labelled]))


def confusion_matrix(predicted, truth, n_modes):
    """
    Confusion counts ``C[i, j]`` = frames of true mode i predicted as mode j.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame (``truth < 0`` ignored).
    n_modes : int
        Number of modes K.

    Returns
    -------
    numpy.ndarray of int, shape (K, K)

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    keep = (truth >= 0) & (predicted >= 0)
    counts = np.zeros((n_modes, n_modes), dtype=int)
    np.add.at(counts, (truth[keep], predicted[keep]), 1)
    return counts


def switch_frames(truth):
    """
    Frames at which the true mode changes (the first frame of each new segment).

    Parameters
    ----------
    truth : array_like of int, shape (T,)
        True mode per frame.

    Returns
    -------
    numpy.ndarray of int

    """
    truth = np.asarray(truth, dtype=int)
    return np.flatnonzero(truth[1:] != truth[:-1]) + 1


def frames_from_switch(truth):
    """
    Distance (in frames) of every frame from the nearest true switch.

    Parameters
    ----------
    truth : array_like of int, shape (T,)
        True mode per frame.

    Returns
    -------
    numpy.ndarray, shape (T,)
        ``min_s |k - s|`` over switch frames s (``inf`` when there is no switch). Frame s
        itself (the first frame of the new mode) has distance 0, the frame before it 1.

    """
    truth = np.asarray(truth, dtype=int)
    switches = switch_frames(truth)
    k = np.arange(truth.size)
    if switches.size == 0:
        return np.full(truth.size, np.inf)
    return np.min(np.abs(k[:, None] - switches[None, :]), axis=1).astype(float)


def switch_latencies(predicted, truth):
    """
    Count the frames from every true switch to its detection (the latency).

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame.

    Returns
    -------
    numpy.ndarray, shape (S,)
        For the switch at frame s into mode m: the smallest ``d >= 0`` with
        ``predicted[s + d] == m`` before the next switch; NaN if never detected. A switch
        anticipated by the recognizer has latency 0.

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    switches = switch_frames(truth)
    ends = np.r_[switches[1:], truth.size]
    out = np.full(switches.size, np.nan)
    for n, (s, end) in enumerate(zip(switches, ends)):
        hits = np.flatnonzero(predicted[s:end] == truth[s])
        if hits.size:
            out[n] = hits[0]
    return out


def score(predicted, truth, n_modes, times=None, window_frames=2):
    """
    All frame-level scores in one dictionary.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        MAP mode and true mode per frame (``truth < 0`` = unlabelled, ignored).
    n_modes : int
        Number of modes K.
    times : array_like, shape (T,), optional
        Frame times (s), to express latencies in seconds.
    window_frames : int
        Errors within this many frames of a true switch count as boundary errors.

    Returns
    -------
    dict
        ``accuracy``, ``frames``, ``errors``, ``errors_near_switch`` (within the window),
        ``errors_far_from_switch`` (the rest), of which ``errors_at_start`` lie within the
        window of the first frame (the filter starts without knowing the mode) and
        ``errors_elsewhere`` do not, ``accuracy_away_from_switches`` (frames farther than
        the window from a switch), ``confusion`` (K x K list), ``switches``,
        ``latency_frames`` (list, None = undetected), ``latency_frames_median``,
        ``latency_frames_max``, ``undetected_switches`` and, with ``times``,
        ``latency_s_median`` and ``latency_s_max``.

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    labelled = truth >= 0
    wrong = (predicted != truth) & labelled
    distance = frames_from_switch(np.where(labelled, truth, -1))
    near = distance <= window_frames
    start = np.arange(truth.size) <= window_frames
    lat = switch_latencies(predicted, truth)
    detected = lat[np.isfinite(lat)]
    out = {
        'accuracy': accuracy(predicted, truth),
        'frames': int(labelled.sum()),
        'errors': int(wrong.sum()),
        'errors_near_switch': int((wrong & near).sum()),
        'errors_far_from_switch': int((wrong & ~near).sum()),
        'errors_at_start': int((wrong & ~near & start).sum()),
        'errors_elsewhere': int((wrong & ~near & ~start).sum()),
        'accuracy_away_from_switches': accuracy(predicted[~near], truth[~near]),
        'window_frames': int(window_frames),
        'confusion': confusion_matrix(predicted, truth, n_modes).tolist(),
        'switches': int(lat.size),
        'latency_frames': [None if not np.isfinite(v) else int(v) for v in lat],
        'latency_frames_median': float(np.median(detected)) if detected.size else None,
        'latency_frames_max': float(np.max(detected)) if detected.size else None,
        'undetected_switches': int(np.count_nonzero(~np.isfinite(lat))),
    }
    if times is not None and detected.size:
        dt = float(np.median(np.diff(np.asarray(times, dtype=float))))
        out['latency_s_median'] = float(np.median(detected)) * dt
        out['latency_s_max'] = float(np.max(detected)) * dt
    return out


# ---------------------------------------------------------------- evaluation on held-out data
# Truth convention of the evaluation streams (:mod:`ocr_nodes.core.sim.minjerk`,
# :mod:`ocr_nodes.core.recognition.evaluation`): library mode index 0 .. K-1 from a reach's
# outward onset to the end of its hold, a negative label on rest and return frames. A
# recognizer may publish one more mode, 'rest' (index ``rest_index``), for those frames.

def masked_accuracy(predicted, expected, mask):
    """
    Share of the frames in ``mask`` where ``predicted == expected``.

    Parameters
    ----------
    predicted, expected : array_like of int, shape (T,)
        Per-frame answers and the right answers.
    mask : array_like of bool, shape (T,)
        Frames that count.

    Returns
    -------
    float
        In [0, 1]; NaN when the mask selects no frame.

    """
    predicted = np.asarray(predicted, dtype=int)
    expected = np.asarray(expected, dtype=int)
    mask = np.asarray(mask, dtype=bool)
    if not np.any(mask):
        return float('nan')
    return float(np.mean(predicted[mask] == expected[mask]))


def onset_latencies(predicted, truth, times, run_frames=3):
    """
    Time from each labelled switch into a library mode to the first run of the right MAP.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        MAP mode and true label per frame (negative truth: rest / return).
    times : array_like, shape (T,)
        Frame times (s).
    run_frames : int
        The MAP must equal the new mode on this many consecutive frames, all before the
        labelled segment ends.

    Returns
    -------
    numpy.ndarray, shape (S,)
        For every frame s >= 1 where the truth changes to a mode m >= 0: ``t[s + d] - t[s]``
        for the smallest ``d >= 0`` with ``predicted[s + d : s + d + run_frames] == m``
        inside the segment; NaN when there is none (undetected).

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    times = np.asarray(times, dtype=float)
    changes = np.flatnonzero(truth[1:] != truth[:-1]) + 1
    ends = np.r_[changes[1:], truth.size]
    out = []
    for s, end in zip(changes, ends):
        mode = truth[s]
        if mode < 0:
            continue
        hit = (predicted[s:end] == mode).astype(int)
        found = math.nan
        if hit.size >= run_frames:
            runs = np.convolve(hit, np.ones(run_frames, dtype=int), mode='valid')
            first = np.flatnonzero(runs == run_frames)
            if first.size:
                found = float(times[s + first[0]] - times[s])
        out.append(found)
    return np.asarray(out, dtype=float)


def mean_log_probability(probabilities, truth, floor=1e-12):
    """
    Mean over the frames labelled with a library mode of log P(true mode).

    Parameters
    ----------
    probabilities : array_like, shape (T, K') with K' >= K
        Posterior per frame.
    truth : array_like of int, shape (T,)
        True mode (negative: not a library mode, skipped).
    floor : float
        Probabilities are clipped below at this (log 0 is -inf).

    Returns
    -------
    float
        NaN when no frame has a library mode.

    """
    probabilities = np.asarray(probabilities, dtype=float)
    truth = np.asarray(truth, dtype=int)
    sel = np.flatnonzero(truth >= 0)
    if sel.size == 0:
        return float('nan')
    return float(np.mean(np.log(np.maximum(probabilities[sel, truth[sel]], floor))))


def spread(values):
    """
    Return max - min of the finite values (NaN when there are none).

    Parameters
    ----------
    values : array_like
        E.g. one accuracy per seed.

    Returns
    -------
    float

    """
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(a.max() - a.min()) if a.size else float('nan')


def _quantile(values, q):
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


#: outward frames scored by their position after the onset (:func:`outward_positions`)
OUTWARD_POSITIONS = 8


def outward_positions(predicted, truth, movement, positions=OUTWARD_POSITIONS):
    """
    Right and scored frames by their position in the outward movement.

    The k-th frame of each run of outward frames (k = 0 at the first, its onset) is counted
    at k; frames from ``positions`` on are not counted. Counts (not rates) so that streams
    and seeds pool by adding them. Where a model-free rule is right from the third or fourth
    frame on and a recognizer is not, this shows it (a mean over the movement hides it).

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        MAP mode and library mode per frame (truth negative off the library's modes).
    movement : array_like of bool, shape (T,)
        Outward-reach frames.
    positions : int
        Positions counted.

    Returns
    -------
    (list of int, list of int)
        Right and scored frames at positions 0 .. positions - 1.

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    outward = np.asarray(movement, dtype=bool) & (truth >= 0)
    right, total = np.zeros(positions, dtype=int), np.zeros(positions, dtype=int)
    k = -1
    for t in range(truth.size):
        k = k + 1 if outward[t] and t and outward[t - 1] and truth[t] == truth[t - 1] else 0
        if outward[t] and k < positions:
            total[k] += 1
            right[k] += int(predicted[t] == truth[t])
    return right.tolist(), total.tolist()


def evaluation_scores(predicted, truth, times, movement=None, settled=None,
                      probabilities=None, rest_index=None, rejected=None, reinitialised=None,
                      run_frames=3):
    """
    Scores of one run on one held-out stream.

    Parameters
    ----------
    predicted : array_like of int, shape (T,)
        MAP mode per frame (``rest_index`` = rest, when the recognizer has a rest mode).
    truth : array_like of int, shape (T,)
        Library mode, negative on rest and return frames.
    times : array_like, shape (T,)
        Frame times (s).
    movement, settled : array_like of bool, shape (T,), optional
        Outward-reach frames and hold frames.
    probabilities : array_like, shape (T, K'), optional
        Posterior (a probabilistic recognizer).
    rest_index : int, optional
        Index of the recognizer's rest mode; then rest and return frames are right when the
        MAP is rest, and the accuracy over all frames is reported too.
    rejected, reinitialised : array_like of bool, shape (T,), optional
        The filter's per-frame flags; counted on rest and return frames.
    run_frames : int
        Run length of :func:`onset_latencies`.

    Returns
    -------
    dict
        ``frames``, ``mode_frames``, ``accuracy`` (library-mode frames), ``movement_accuracy``,
        ``settled_accuracy``, ``rest_accuracy`` and ``all_accuracy`` (None without a rest
        mode), ``latency_s`` (list, None = undetected), ``latency_s_median``,
        ``latency_s_p90``, ``onsets``, ``undetected_onsets``, ``mean_log_p_true`` (None
        without probabilities), ``rest_rejected`` and ``rest_reinitialised`` (None without
        the flags), ``outward_right`` and ``outward_frames`` (:func:`outward_positions`;
        None without ``movement``).

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    mode = truth >= 0
    rest = ~mode

    def _finite(v):
        return None if v is None or not np.isfinite(v) else float(v)

    lat = onset_latencies(predicted, truth, times, run_frames=run_frames)
    out = {
        'frames': int(truth.size), 'mode_frames': int(mode.sum()),
        'accuracy': _finite(masked_accuracy(predicted, truth, mode)),
        'movement_accuracy': None if movement is None else _finite(
            masked_accuracy(predicted, truth, mode & np.asarray(movement, dtype=bool))),
        'settled_accuracy': None if settled is None else _finite(
            masked_accuracy(predicted, truth, mode & np.asarray(settled, dtype=bool))),
        'rest_accuracy': None, 'all_accuracy': None,
        'latency_s': [None if not np.isfinite(v) else float(v) for v in lat],
        'latency_s_median': _quantile(lat, 50), 'latency_s_p90': _quantile(lat, 90),
        'onsets': int(lat.size), 'undetected_onsets': int(np.count_nonzero(~np.isfinite(lat))),
        'mean_log_p_true': None if probabilities is None else _finite(
            mean_log_probability(probabilities, truth)),
        'rest_rejected': None if rejected is None else int(
            np.count_nonzero(np.asarray(rejected, dtype=bool) & rest)),
        'rest_reinitialised': None if reinitialised is None else int(
            np.count_nonzero(np.asarray(reinitialised, dtype=bool) & rest)),
    }
    out['outward_right'], out['outward_frames'] = (
        (None, None) if movement is None else outward_positions(predicted, truth, movement))
    if rest_index is not None:
        expected = np.where(mode, truth, int(rest_index))
        out['rest_accuracy'] = _finite(masked_accuracy(predicted, expected, rest))
        out['all_accuracy'] = _finite(masked_accuracy(predicted, expected,
                                                      np.ones(truth.size, dtype=bool)))
    return out
