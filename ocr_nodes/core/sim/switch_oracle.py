"""
How soon can any detector tell a switch? The oracle bound of the demo streams (sec. 4.3).

The recognizer of ch. 4 sees the hand relative to the shoulder, with tracker noise, and has
to infer from it which primitive the person follows. An oracle that knows more than any
filter can, namely the person's arm state and the instant of each switch and the
receding-horizon model of every mode (eq. (4.3), the person's own problem), still has to
tell the new mode from the others by the reported hand positions. For each switch of a
simulated motion (:func:`ocr_nodes.core.sim.demo_data.simulate_person`) the hand path under
every mode is re-simulated from the state at the switch (re-planned at the person's rate,
the primitive's weights), and the oracle's posterior over "the new mode is a" combines the
prior of eq. (4.2) for the frame interval with the Gaussian likelihoods of the frames seen
since the switch. Its error probability k frames after the switch (Monte Carlo over the
tracker noise; for two modes with equal priors it is Phi(-sqrt(D / 2)), D the expected
log-likelihood ratio, which the tests check) is a floor for any recognizer's on the same
stream: `ocr report-recognition --switch-information` prints it next to the goal of
errors only within two frames of a switch.
"""
import math

import numpy as np

from ocr_nodes.core.sim.demo_data import sample_motion


def rollout(library, ocp, x0, t0, mode, times, control_rate_hz):
    """
    States of the person's receding-horizon model in one mode from a given state.

    The loop of :func:`ocr_nodes.core.sim.demo_data.simulate_person` with the primitive's
    weights: re-plan every 1 / ``control_rate_hz`` from the current state, follow the plan
    in between.

    Parameters
    ----------
    library : PrimitiveLibrary
        Primitives (targets, weights).
    ocp : CubicOCP
        The person's forward problem.
    x0 : array_like, shape (2 nq,)
        State at ``t0``.
    t0 : float
        Start time (s).
    mode : int
        Mode followed from ``t0`` on.
    times : array_like, shape (K,)
        Sample times >= ``t0`` (s).
    control_rate_hz : float
        Re-planning rate.

    Returns
    -------
    numpy.ndarray, shape (K, 2 nq)

    """
    prim = library.primitives[int(mode)]
    times = np.asarray(times, dtype=float)
    dt = 1.0 / float(control_rate_hz)
    x = np.asarray(x0, dtype=float).copy()
    t, plan, warm = float(t0), None, None
    out = np.empty((times.size, x.size))
    for k, tk in enumerate(times):
        if tk < t0 - 1e-9:
            raise ValueError('rollout: sample time %.3f s before the start %.3f s' % (tk, t0))
        while True:
            if plan is None:   # one solve per re-planning instant
                sol = ocp.solve(x, prim.target_array, prim.w_p, prim.w_v, warm=warm)
                plan = warm = np.asarray(sol.z, dtype=float)
            if tk <= t + dt + 1e-9:
                break
            x = np.asarray(ocp.state_at(x[None, :], plan[None, :], dt), dtype=float)[0]
            t, plan = t + dt, None
        out[k] = np.asarray(ocp.state_at(x[None, :], plan[None, :], tk - t), dtype=float)[0]
    return out


def map_error_rates(means, truth, sigma, log_prior, draws, rng):
    """
    Probability that the MAP hypothesis is wrong after each frame, by Monte Carlo.

    Observations are ``means[truth]`` plus independent N(0, sigma^2 I) noise per frame; the
    posterior of hypothesis h after frames 0..k is proportional to
    exp(log_prior[h] + sum_j log N(y_j; means[h, j], sigma^2 I)); ties are broken at random.

    Parameters
    ----------
    means : numpy.ndarray, shape (H, K, d)
        Predicted observations of every hypothesis at K frames.
    truth : int
        Index of the hypothesis that generates the data.
    sigma : float
        Noise standard deviation per axis.
    log_prior : numpy.ndarray, shape (H,)
        Log prior of each hypothesis (up to a constant).
    draws : int
        Monte Carlo draws of the noise.
    rng : numpy.random.Generator
        Source of the noise.

    Returns
    -------
    numpy.ndarray, shape (K,)
        Share of the draws in which the MAP after frames 0..k is not ``truth``.

    """
    means = np.asarray(means, dtype=float)
    y = means[truth][None] + float(sigma) * rng.standard_normal((int(draws),) + means.shape[1:])
    loglik = -np.sum((y[:, None] - means[None]) ** 2, axis=3) / (2.0 * float(sigma) ** 2)
    score = np.cumsum(loglik, axis=2) + np.asarray(log_prior, dtype=float)[None, :, None]
    # ties (identical predictions, equal priors) broken at random, not towards index 0
    score += 1e-9 * rng.random(score.shape)
    return np.mean(np.argmax(score, axis=1) != int(truth), axis=0)


def switch_information(library, motion, ocp, arm, rate_hz, noise_std_m, frames=5,
                       draws=4000, rng=None, control_rate_hz=None):
    """
    Oracle error probabilities after every switch of a simulated motion.

    Parameters
    ----------
    library : PrimitiveLibrary
        The primitives the person switches between.
    motion : PersonMotion
        The person's motion (:func:`ocr_nodes.core.sim.demo_data.simulate_person`).
    ocp : CubicOCP
        The person's forward problem.
    arm : Arm3D
        The person's arm (``fk``: hand relative to the shoulder, what the recognizer sees).
    rate_hz : float
        Frame rate of the stream.
    noise_std_m : float
        Tracker noise per joint and axis (m); the hand relative to the shoulder carries
        sqrt(2) times it.
    frames : int
        Frames after each switch (the switch frame is frame 0).
    draws : int
        Monte Carlo draws per switch.
    rng : numpy.random.Generator, optional
        Source of the noise (default seeded 0).
    control_rate_hz : float, optional
        The person's re-planning rate (default: that of the motion).

    Returns
    -------
    list of dict
        Per switch, the start of the stream first (``old`` = -1, uniform prior):
        ``frame``, ``time_s``, ``old``, ``new``, ``closest`` (the mode with the
        smallest expected log-likelihood ratio against the new one after ``frames``
        frames), ``expected_llr`` (mode -> list over frames of the expected log-likelihood
        ratio of the new mode against it) and ``error`` (list over frames 0..frames-1 of
        the oracle's probability of a wrong MAP).

    """
    rng = np.random.default_rng(0) if rng is None else rng
    if control_rate_hz is None:
        steps = np.diff(motion.control_times)
        control_rate_hz = 1.0 / float(np.median(steps)) if steps.size else 30.0
    frame_times = np.arange(0.0, motion.duration_s - 1e-9, 1.0 / float(rate_hz))
    states, labels = sample_motion(motion, ocp, frame_times)
    sigma = math.sqrt(2.0) * float(noise_std_m)
    log_p = np.log(np.maximum(library.switching_matrix(dt=1.0 / float(rate_hz)), 1e-300))
    out = []
    # the start of the stream counts as a switch from no mode: uniform prior, as the filter's
    # initial particles (the person starts at rest)
    for f in np.r_[0, np.flatnonzero(labels[1:] != labels[:-1]) + 1]:
        old, new = (int(labels[f - 1]) if f > 0 else -1), int(labels[f])
        prior = log_p[old] if old >= 0 else np.zeros(library.n_modes)
        last = min(int(f) + int(frames), frame_times.size)
        times = frame_times[f:last]
        # the first re-plan of the new segment: the state the oracle is given
        s = max(0, int(np.searchsorted(motion.control_times, frame_times[f], side='left')) - 1)
        while s > 0 and motion.modes[s - 1] == new:
            s -= 1
        means = np.empty((library.n_modes, times.size, 3))
        for a in range(library.n_modes):
            path = (states[f:last] if a == new else
                    rollout(library, ocp, motion.states[s], motion.control_times[s], a, times,
                            control_rate_hz))
            means[a] = arm.fk(path[:, :arm.nq])
        gap = np.cumsum(np.sum((means - means[new][None]) ** 2, axis=2), axis=1) / (
            2.0 * sigma ** 2)
        others = [a for a in range(library.n_modes) if a != new]
        error = map_error_rates(means, new, sigma, prior, draws, rng)
        out.append({'frame': int(f), 'time_s': float(frame_times[f]), 'old': old, 'new': new,
                    'closest': int(min(others, key=lambda a: gap[a, -1])),
                    'expected_llr': {int(a): gap[a].tolist() for a in others},
                    'error': error.tolist()})
    return out
