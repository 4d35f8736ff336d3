"""
A model-free baseline recognizer: the target the hand is heading for.

No dynamics, no costs, no particles: at each frame the hand's velocity is the least-squares
slope of its observed positions over the last ``velocity_window_s``; the hand is
extrapolated at that constant velocity over the horizons ``0, dh, ..., horizon_s``, and the
MAP mode is the primitive whose target c_m comes closest to any of the extrapolated points,

    m* = argmin_m  min_{h in H}  | y_k + h v_k - c_m |.

Rest rule (only with ``with_rest``, for a recognizer whose mode list ends in a rest mode):
the rest position is the mean observed hand over the first ``rest_calibration_s`` of the
stream (streams start at rest, as a tracker's calibration pose does); a frame is 'rest'
when the hand is slower than ``rest_speed_mps`` and within ``rest_radius_m`` of that
position. Missing frames repeat the previous answer (mode 0 before the first observation).
Deterministic: same input, same output.
"""
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BaselineConfig:
    """
    Settings of :func:`nearest_target_map`.

    Attributes
    ----------
    horizon_s : float
        Longest extrapolation (s).
    horizon_step_s : float
        Spacing of the extrapolation horizons (s).
    velocity_window_s : float
        Frames within this time before the current one give the velocity (s).
    rest_calibration_s : float
        The rest position is the mean hand over this first part of the stream (s).
    rest_speed_mps : float
        Below this hand speed, and
    rest_radius_m : float
        within this distance of the rest position, the frame is 'rest'.

    """

    horizon_s: float = 0.4
    horizon_step_s: float = 0.05
    velocity_window_s: float = 0.15
    rest_calibration_s: float = 0.3
    rest_speed_mps: float = 0.2
    rest_radius_m: float = 0.12


def hand_velocity(times, hand, window_s):
    """
    Least-squares slope of the observed hand over a trailing window.

    Parameters
    ----------
    times : array_like, shape (T,)
        Frame times (s).
    hand : array_like, shape (T, 3)
        Hand positions (NaN rows = missing).
    window_s : float
        Frames with ``t_k - window_s <= t <= t_k`` are used.

    Returns
    -------
    numpy.ndarray, shape (T, 3)
        Velocity (m/s); zero where fewer than two observed frames lie in the window, NaN
        where frame k itself is missing.

    """
    times = np.asarray(times, dtype=float)
    hand = np.asarray(hand, dtype=float)
    seen = np.all(np.isfinite(hand), axis=1)
    out = np.full(hand.shape, np.nan)
    for k in np.flatnonzero(seen):
        sel = seen & (times <= times[k]) & (times >= times[k] - window_s - 1e-9)
        sel[k + 1:] = False
        if np.count_nonzero(sel) < 2:
            out[k] = 0.0
            continue
        dt = times[sel] - times[sel].mean()
        out[k] = dt @ (hand[sel] - hand[sel].mean(axis=0)) / (dt @ dt)
    return out


def nearest_target_map(times, hand, targets, config=None, with_rest=False):
    """
    MAP mode per frame of the constant-velocity nearest-target baseline.

    Parameters
    ----------
    times : array_like, shape (T,)
        Frame times (s).
    hand : array_like, shape (T, 3)
        Hand relative to the shoulder, body frame (NaN rows = missing): what the recognizer
        is given (:func:`ocr_nodes.core.recognition.offline.track_observations`).
    targets : array_like, shape (K, 3)
        The primitives' targets in mode order.
    config : BaselineConfig, optional
        Settings (default ``BaselineConfig()``).
    with_rest : bool
        Also answer rest (index K) by the rest rule.

    Returns
    -------
    numpy.ndarray of int, shape (T,)
        Mode index per frame (K = rest with ``with_rest``).

    """
    config = BaselineConfig() if config is None else config
    times = np.asarray(times, dtype=float)
    hand = np.asarray(hand, dtype=float)
    targets = np.asarray(targets, dtype=float)
    seen = np.all(np.isfinite(hand), axis=1)
    velocity = hand_velocity(times, hand, config.velocity_window_s)
    horizons = np.arange(0.0, config.horizon_s + 1e-9, config.horizon_step_s)
    rest = None
    if with_rest:
        early = seen & (times <= times[0] + config.rest_calibration_s) if times.size else seen
        if np.any(early):
            rest = hand[early].mean(axis=0)
    out = np.zeros(times.size, dtype=int)
    last = 0
    for k in range(times.size):
        if seen[k]:
            path = hand[k][None, :] + horizons[:, None] * velocity[k][None, :]    # (H, 3)
            dist = np.linalg.norm(path[:, None, :] - targets[None, :, :], axis=2)   # (H, K)
            last = int(np.argmin(dist.min(axis=0)))
            if (rest is not None and np.linalg.norm(velocity[k]) < config.rest_speed_mps
                    and np.linalg.norm(hand[k] - rest) < config.rest_radius_m):
                last = targets.shape[0]
        out[k] = last
    return out
