"""
The state-known recognizer: what the model's one-step predictions can tell on a track.

A diagnostic of issue #15, beside the particle filter and the model-free baseline: it knows
the arm's state at every frame and so shows how far the model itself, not the filter, goes.
The state x_k is the closed-form inverse kinematics of the tracked shoulder, elbow and hand
(the ingest of the recognizer node, :func:`ocr_nodes.core.tracking.ingest.replay_samples`)
with the joint velocities by a centred difference over ``velocity_window_s`` (it uses the
next frames: an oracle of the state, not an online estimate). From x_k-1 every mode's
receding-horizon plan is solved with the recognizer's own transition (eqs. (4.3), (4.4),
:class:`~ocr_nodes.core.recognition.transition.RecedingHorizonTransition`, warm-started
from the mode's plan of the frame before) and the forward algorithm of the hybrid system
runs over the modes with the recognizer's switching chain (4.2) and observation likelihood
(4.7)::

    alpha_k(m) ~ p(y_k | y^_k(m)) sum_i alpha_k-1(i) P[i, m]

No particles and no process noise. ``relative=True`` predicts the hand's displacement over
the frame instead, y^_k(m) = y_k-1 + g(F(x_k-1, m)) - g(x_k-1), so that the model's hand
g(x) of the IK state, which differs from the tracked hand where the model's limbs differ
from the track's (the IK takes the limbs' directions), cancels; on the real reaches that
offset is ~1 cm (median) and the displacement scores worse (README, #15).
"""
from dataclasses import dataclass, replace

import numpy as np

from ocr_nodes.core.recognition.filter import logsumexp
from ocr_nodes.core.recognition.offline import config_for_track, track_observations
from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
from ocr_nodes.core.tracking.ingest import replay_samples

#: window of the centred difference of the joint angles (s): about one frame at 7.5 Hz
VELOCITY_WINDOW_S = 0.13


@dataclass(frozen=True)
class OracleRun:
    """
    The state-known recognizer over a track.

    Attributes
    ----------
    mode_names : tuple of str
        The recognizer's modes (the library's, then ``rest`` where it has one).
    times : numpy.ndarray, shape (T,)
        Frame times from the first frame (s).
    probabilities : numpy.ndarray, shape (T, K)
        Forward-algorithm posterior of the modes after each frame.
    map_index : numpy.ndarray of int, shape (T,)
        Its MAP mode.
    one_step_index : numpy.ndarray of int, shape (T,)
        The mode whose prediction explains the frame best (the likelihood alone, no chain;
        -1 where the frame was not scored).
    scored : numpy.ndarray of bool, shape (T,)
        Frames with a likelihood (the state of the frame before and the hand present).
    offset_m : numpy.ndarray, shape (T,)
        |y_k - g(x_k)|: the distance of the model's hand of the IK state from the tracked
        hand (NaN where either is missing).

    """

    mode_names: tuple
    times: np.ndarray
    probabilities: np.ndarray
    map_index: np.ndarray
    one_step_index: np.ndarray
    scored: np.ndarray
    offset_m: np.ndarray


def tracked_states(samples, window_s=VELOCITY_WINDOW_S):
    """
    Joint states (q, qd) of ingested frames: IK angles, velocities by a centred difference.

    Parameters
    ----------
    samples : list of ArmSample or None
        :func:`~ocr_nodes.core.tracking.ingest.replay_samples` of a track.
    window_s : float
        The difference spans the last frame at or before ``t - window_s / 2`` and the
        first at or after ``t + window_s / 2`` (at least the neighbours), among the present
        frames; one-sided at the ends of the track.

    Returns
    -------
    numpy.ndarray, shape (T, 2 nq)
        NaN rows where a frame is missing.

    """
    present = [k for k, s in enumerate(samples) if s is not None]
    if not present:
        return np.full((len(samples), 8), np.nan)
    nq = samples[present[0]].q.size
    states = np.full((len(samples), 2 * nq), np.nan)
    t = np.array([samples[k].stamp for k in present])
    q = np.array([samples[k].q for k in present])
    # the last frame at or before t - window / 2 and the first at or after t + window / 2
    # (to a microsecond: stamps are sums of rounded intervals)
    half = 0.5 * float(window_s) - 1e-6
    for row, k in enumerate(present):
        lo = max(0, min(row - 1, int(np.searchsorted(t, t[row] - half, side='right')) - 1))
        hi = min(len(present) - 1, max(row + 1, int(np.searchsorted(t, t[row] + half))))
        if hi == lo or t[hi] <= t[lo]:
            continue
        states[k, :nq] = q[row]
        states[k, nq:] = (q[hi] - q[lo]) / (t[hi] - t[lo])
    return states


def state_known_run(track, library, config=None, relative=False,
                    velocity_window_s=VELOCITY_WINDOW_S, recognizer=None):
    """
    Run the state-known recognizer (module docstring) over a track.

    Parameters
    ----------
    track : SkeletonTrack
        The skeleton stream (3D arm).
    library : PrimitiveLibrary
        Modes.
    config : RecognizerConfig, optional
        The recognizer's settings (the rest mode, tau, noise, plan path, tiers); its
        subject comes from the tracked limbs unless it fixes ``height_m``, as in
        :func:`~ocr_nodes.core.recognition.offline.recognize_track`. Its
        ``velocity_window_s`` (observing the hand's velocity) is not used here.
    relative : bool
        Predict the hand's displacement over the frame (module docstring); default the
        hand itself, as the filter does.
    velocity_window_s : float
        Window of the state's joint velocities (:func:`tracked_states`).
    recognizer : Recognizer, optional
        A prebuilt recognizer whose model, transition and noise are used.

    Returns
    -------
    OracleRun

    """
    obs = track_observations(track)
    recognizer = _recognizer_for(obs, library, config, recognizer)
    model, noise = recognizer.model, observation_noise_of(recognizer)
    states = tracked_states(replay_samples(track), velocity_window_s)
    hand = np.asarray(obs.hand, dtype=float)
    n_frames, k = hand.shape[0], int(model.n_modes)
    modes = np.arange(k)
    model_hand = np.full_like(hand, np.nan)
    finite = np.all(np.isfinite(states), axis=1)
    if np.any(finite):
        model_hand[finite] = _hand(recognizer, states[finite])
    offset = np.linalg.norm(hand - model_hand, axis=1)
    log_alpha = np.log(np.bincount(model.initial_modes, minlength=k) / model.initial_modes.size)
    memory = None
    filter_probs = np.zeros((n_frames, k))
    one_step = np.full(n_frames, -1, dtype=int)
    scored = np.zeros(n_frames, dtype=bool)
    for f in range(n_frames):
        log_lik = None
        if f > 0:
            model.dt = float(obs.times[f] - obs.times[f - 1])
        if f > 0 and finite[f - 1] and np.all(np.isfinite(hand[f])):
            x_next, memory, _ = model.predict(np.repeat(states[f - 1][None, :], k, axis=0),
                                              modes, memory)
            predicted = np.full((k, hand.shape[1]), np.nan)
            ok = np.all(np.isfinite(x_next), axis=1)
            if np.any(ok):
                predicted[ok] = _hand(recognizer, x_next[ok])
            if relative:
                base = hand[f - 1] - model_hand[f - 1]
                predicted = predicted + (base if np.all(np.isfinite(base)) else np.nan)
            residual = hand[f][None, :] - predicted
            good = np.all(np.isfinite(residual), axis=1)
            if np.any(good):
                log_lik = np.full(k, -np.inf)
                log_lik[good] = noise.logpdf(residual[good])
                one_step[f] = int(np.argmax(log_lik))
                scored[f] = True
        if f > 0:
            log_alpha = chain_step(log_alpha, model.switching_matrix())
        if log_lik is not None and np.isfinite(logsumexp(log_alpha + log_lik)):
            log_alpha = log_alpha + log_lik
        log_alpha = log_alpha - logsumexp(log_alpha)
        filter_probs[f] = np.exp(log_alpha)
    library_of = recognizer.filter_modes
    probabilities = library_posterior(filter_probs, library_of, recognizer.n_modes)
    one_step = np.where(one_step >= 0, library_of[np.maximum(one_step, 0)], -1)
    return OracleRun(mode_names=tuple(recognizer.mode_names), times=obs.times,
                     probabilities=probabilities,
                     map_index=np.argmax(probabilities, axis=1).astype(int),
                     one_step_index=one_step, scored=scored, offset_m=offset)


def _hand(recognizer, states):
    """Return the hand position of states (N, 2 nq): g of eq. (4.1) without a velocity."""
    return recognizer.arm.fk(np.asarray(states)[:, :recognizer.arm.nq])


def state_known_recognizer(track, library, config=None):
    """
    Build the recognizer whose model, transition and noise the state-known runs use.

    Parameters
    ----------
    track : SkeletonTrack
        The skeleton stream: its tracked limbs give the subject unless ``config`` fixes
        ``height_m`` (:func:`~ocr_nodes.core.recognition.offline.config_for_track`).
    library : PrimitiveLibrary
        Modes.
    config : RecognizerConfig, optional
        Settings (its ``velocity_window_s`` is not used: the oracle scores positions).

    Returns
    -------
    Recognizer

    """
    return _recognizer_for(track_observations(track), library, config, None)


def _recognizer_for(obs, library, config, recognizer):
    """Return ``recognizer``, or one for the track's subject (its limbs) and ``config``."""
    if recognizer is None:
        config = config_for_track(RecognizerConfig() if config is None else config, obs)
        recognizer = Recognizer(library, replace(config, velocity_window_s=0.0),
                                np.random.default_rng(0))
    if recognizer.arm.nq != 4:
        raise ValueError('the state-known recognizer needs the 3D arm')
    return recognizer


#: the keys of :func:`turning_samples`, one value per scored outward frame
TURNING_KEYS = ('position', 'along_plan', 'along_observed', 'across_plan', 'across_observed',
                'plan_tf_s', 'remaining_s', 'heading_deg')
#: half the span of the observed hand's second difference (s): two frames at 30 Hz
ACCELERATION_HALF_SPAN_S = 1.0 / 15.0
#: step of the planned hand's second difference (s); the plans are smooth
PLAN_STEP_S = 0.01


def turning_samples(track, library, truth, movement, config=None, recognizer=None,
                    velocity_window_s=VELOCITY_WINDOW_S):
    """
    Compare the true mode's planned hand acceleration with the track's on outward frames.

    At each outward frame k, the plan of the labelled mode from the tracked state x_k (as in
    :func:`state_known_run`) gives the hand's acceleration at the plan's start (a second
    difference of its hand over ``PLAN_STEP_S``); the track gives the observed one (a
    second difference over ``ACCELERATION_HALF_SPAN_S`` either side, at least a frame).
    Both are split along the observed velocity (speeding up, slowing down) and across it
    (turning): where the model and the person differ in the one-step predictions of
    eq. (4.12) (``docs/recognition-on-people.md``). The observed figures need a low-noise
    track: with tracker noise sigma the second difference has noise sigma sqrt(6) /
    (``ACCELERATION_HALF_SPAN_S``)^2, 8.8 m/s^2 for 1.6 cm.

    Parameters
    ----------
    track, library
        As :func:`state_known_run`.
    truth : numpy.ndarray of int, shape (T,)
        The library mode of each frame (negative: none).
    movement : numpy.ndarray of bool, shape (T,)
        Outward frames; each run of them is one movement.
    config, recognizer, velocity_window_s
        As :func:`state_known_run`.

    Returns
    -------
    dict
        ``TURNING_KEYS`` -> list of float, one entry per outward frame whose state and
        differences exist: its position in its movement (0 at the onset, 1 at the end),
        the accelerations along and across the motion (m/s^2, the across ones as
        magnitudes), the plan's duration and the time left to the movement's end (s),
        and the angle between the observed velocity and the direction to the target (deg).

    """
    obs = track_observations(track)
    recognizer = _recognizer_for(obs, library, config, recognizer)
    model = recognizer.model
    states = tracked_states(replay_samples(track), velocity_window_s)
    hand, times = np.asarray(obs.hand, dtype=float), np.asarray(obs.times, dtype=float)
    truth = np.asarray(truth, dtype=int)
    movement = np.asarray(movement, dtype=bool)
    n = hand.shape[0]
    out = {key: [] for key in TURNING_KEYS}
    if n < 3:
        return out
    span = max(1, int(round(ACCELERATION_HALF_SPAN_S / max(np.median(np.diff(times)), 1e-9))))
    starts = np.flatnonzero(movement & ~np.r_[False, movement[:-1]])
    memory = {}
    for a in starts:
        b = a
        while b + 1 < n and movement[b + 1]:
            b += 1
        for k in range(max(a, span), min(b, n - 1 - span) + 1):
            m = int(truth[k])
            near = hand[[k - span, k - 1, k, k + 1, k + span]]
            if m < 0 or not (np.all(np.isfinite(states[k])) and np.all(np.isfinite(near))):
                continue
            model.dt = float(times[k + 1] - times[k])
            _, memory[m], _ = model.predict(states[k][None, :], np.array([m]), memory.get(m))
            z = memory[m]['z'][0, m]
            if not np.all(np.isfinite(z)):
                memory.pop(m)
                continue
            h = PLAN_STEP_S
            plan = _hand(recognizer, recognizer.transition.planned_states(
                m, states[k], z, np.array([0.0, h, 2.0 * h])))
            a_plan = (plan[2] - 2.0 * plan[1] + plan[0]) / h ** 2
            a_obs = (hand[k + span] - 2.0 * hand[k] + hand[k - span]) / (
                0.5 * (times[k + span] - times[k - span])) ** 2
            v_obs = (hand[k + 1] - hand[k - 1]) / (times[k + 1] - times[k - 1])
            speed = float(np.linalg.norm(v_obs))
            if speed <= 0.0:
                continue
            u = v_obs / speed
            to_target = recognizer.transition.targets[m] - hand[k]
            cos = float(to_target @ u) / max(float(np.linalg.norm(to_target)), 1e-12)
            along_plan, along_obs = float(a_plan @ u), float(a_obs @ u)
            values = ((k - a) / float(b - a + 1), along_plan, along_obs,
                      float(np.linalg.norm(a_plan - along_plan * u)),
                      float(np.linalg.norm(a_obs - along_obs * u)), float(np.exp(z[-1])),
                      float(times[b] - times[k]),
                      float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
            for key, value in zip(TURNING_KEYS, values):
                out[key].append(value)
    return out


def turning_summary(samples, parts=3):
    """
    Medians of :func:`turning_samples` by part of the movement (thirds by default).

    Parameters
    ----------
    samples : dict
        ``TURNING_KEYS`` -> list (several streams' lists may be joined).
    parts : int
        Equal parts of the movement by position.

    Returns
    -------
    list of dict
        Per part: ``from``, ``to`` (positions), ``frames`` and the median of every other
        key (None without frames).

    """
    position = np.asarray(samples['position'], dtype=float)
    rows = []
    for i in range(int(parts)):
        lo, hi = i / parts, (i + 1) / parts
        sel = (position >= lo) & ((position < hi) if i + 1 < parts else (position <= hi))
        row = {'from': lo, 'to': hi, 'frames': int(np.count_nonzero(sel))}
        for key in TURNING_KEYS[1:]:
            values = np.asarray(samples[key], dtype=float)[sel]
            row[key] = float(np.median(values)) if values.size else None
        rows.append(row)
    return rows


def library_posterior(probabilities, library_of, n_modes):
    """
    Posterior of the library's modes: the filter modes' summed over each mode's families.

    Parameters
    ----------
    probabilities : numpy.ndarray, shape (T, K_filter)
        Posterior of the filter's modes (a mode planned on two families is two of them,
        ``plan_path='both'``).
    library_of : numpy.ndarray of int, shape (K_filter,)
        The library mode of each filter mode (``Recognizer.filter_modes``).
    n_modes : int
        Modes of the library (rest included).

    Returns
    -------
    numpy.ndarray, shape (T, n_modes)

    """
    out = np.zeros((probabilities.shape[0], int(n_modes)))
    np.add.at(out, (slice(None), np.asarray(library_of, dtype=int)), probabilities)
    return out


def chain_step(log_alpha, matrix):
    """
    Return log sum_i alpha(i) P[i, m] for every m: the prediction of the forward algorithm.

    Parameters
    ----------
    log_alpha : numpy.ndarray, shape (K,)
        Log posterior of the modes.
    matrix : numpy.ndarray, shape (K, K)
        P[i, m] = P(m_k+1 = m | m_k = i), eq. (4.2).

    Returns
    -------
    numpy.ndarray, shape (K,)

    """
    with np.errstate(divide='ignore'):
        terms = log_alpha[:, None] + np.log(np.asarray(matrix, dtype=float))
    return np.array([logsumexp(terms[:, m]) for m in range(terms.shape[1])])


def observation_noise_of(recognizer):
    """Return the recognizer's observation likelihood p(y | x) (eq. (4.7)), positions only."""
    noise = recognizer.filter.noise
    dim = 3 if recognizer.arm.nq == 4 else 2
    if noise.dim == dim:
        return noise
    return noise.marginal(np.arange(noise.dim) < dim)
