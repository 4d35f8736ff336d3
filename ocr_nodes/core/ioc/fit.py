"""
Fit the cost weights of one recorded action: track -> segment -> IK -> smoothing -> estimate.

The data path of thesis sec. 3.2 for a skeleton stream:

1. segment: frames whose bag time lies in [start, end] (both 0 = the whole track); the
   segment bounds give t_f (t_f = end - start when they are given, else first to last
   frame); the time axis is the header stamps when they are usable, else the bag times;
2. body frame at the shoulder (x forward, y left, z up;
   :mod:`ocr_nodes.core.tracking.bodyframe`);
3. joint angles by closed-form inverse kinematics (:mod:`ocr_nodes.core.tracking.ik`): the
   3D arm of appendix A for reaching, the planar arm of appendix B for punching (eq. (3.12));
4. smoothing and differentiation (:mod:`ocr_nodes.core.tracking.smoothing`) evaluated on the
   M-point grid of eq. (3.1), torques by inverse dynamics (eq. (A.17) / (B.3));
5. estimation (:mod:`ocr_nodes.core.ioc`): ``method='cubic'`` projects the segment onto
   the forward solver's cubic family and solves its stationarity conditions;
   ``method='ml'`` (default) refines that estimate to the forward-optimal trajectory that
   fits the tracked segment directions best (:mod:`ocr_nodes.core.ioc.ml`);
   ``method='kkt'`` solves the thesis's discrete KKT conditions (3.8)-(3.10) on the
   smoothed grid data. Every method reports the residual blocks of eqs. (3.3)-(3.6) of the
   smoothed grid data at the estimate (so the methods are comparable);
6. the estimate is placed on the shipped cluster map (``lookup_cluster``).

Models and estimators are built once per (action, H, m, M) and cached.
"""
import dataclasses
from dataclasses import dataclass, field
import functools
import math
import time

import numpy as np
from ocr_nodes.core.blas import single_thread
from ocr_nodes.core.ioc.cubic import CubicIOC
from ocr_nodes.core.ioc.cubic_fit import canonical_cubic, fit_cubic, fit_cubic_directions
from ocr_nodes.core.ioc.defaults import (DEFAULT_HEIGHT_M, DEFAULT_MASS_KG, DEFAULT_METHOD,
                                         METHODS, N_POINTS)
from ocr_nodes.core.ioc.kkt import KKTIOC
from ocr_nodes.core.ioc.ml import MLRefinement
from ocr_nodes.core.model.arms import arm_for
from ocr_nodes.core.tracking.bodyframe import arm_points
from ocr_nodes.core.tracking.ik import arm_angles
from ocr_nodes.core.tracking.smoothing import smooth


ACTIONS = ('reach', 'punch')
#: fewest frames a segment may have (a cubic per joint has 4 coefficients)
MIN_FRAMES = 6
#: largest share of frames that may miss an arm joint (they are dropped)
MAX_MISSING = 0.2


class FitError(ValueError):
    """The input cannot be fitted (bad segment, missing or non-finite data, bad option)."""


@dataclass(frozen=True)
class FitResult:
    """
    Weights estimated from one recorded action and what they were computed from.

    Attributes
    ----------
    log10_wp, log10_wv : float
        log10 of the estimated weights (``ioc.LOG10_FLOOR`` for a weight at 0).
    residuals : dict
        RMS residuals 'state', 'costate', 'control', 'terminal' of eqs. (3.3)-(3.6) of the
        smoothed grid data at the estimate.
    condition_number : float
        Of the column-normalised reduced weight system.
    wp_identifiable, wv_identifiable : bool
        Identifiability flags (:func:`ocr_nodes.core.ioc.diagnostics.diagnostics`).
    cluster : int or None
        Cluster of the estimate on the shipped map (None without a map).
    tf : float
        Duration t_f of the segment, s.
    frames : int
        Frames used.
    fit_ms : float
        Wall-clock time of the fit (IK, smoothing, torques, estimation), ms.
    success : bool
        Whether a finite estimate was obtained.
    message : str
        One-line summary.
    t : numpy.ndarray
        (M,) grid times from the start of the segment, s.
    q, qd, qdd, u : numpy.ndarray
        (M, nq) smoothed angles, velocities, accelerations and inverse-dynamics torques.
    method, action : str
        Estimator and action.
    w_p, w_v : float
        The weights themselves.
    extra : dict
        Diagnostics: singular values, se_log10, at_bound, relative residual, smoothing
        parameters, observed frames (t_obs, q_obs), the cubic fit (q_cubic on the grid).

    """

    log10_wp: float
    log10_wv: float
    residuals: dict
    condition_number: float
    wp_identifiable: bool
    wv_identifiable: bool
    cluster: object
    tf: float
    frames: int
    fit_ms: float
    success: bool
    message: str
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u: np.ndarray
    method: str = DEFAULT_METHOD
    action: str = 'reach'
    w_p: float = 0.0
    w_v: float = 0.0
    extra: dict = field(default_factory=dict)

    def to_dict(self, arrays=False):
        """
        JSON-ready summary.

        Parameters
        ----------
        arrays : bool
            Include the processed grid arrays (t, q, qd, qdd, u).

        Returns
        -------
        dict
            Scalars, residuals, cluster and diagnostics (non-finite numbers as None).

        """
        def num(v):
            v = float(v)
            return v if math.isfinite(v) else None

        out = {
            'action': self.action, 'method': self.method, 'success': bool(self.success),
            'message': self.message, 'log10_wp': num(self.log10_wp),
            'log10_wv': num(self.log10_wv), 'w_p': num(self.w_p), 'w_v': num(self.w_v),
            'residuals': {k: num(v) for k, v in self.residuals.items()},
            'condition_number': num(self.condition_number),
            'wp_identifiable': bool(self.wp_identifiable),
            'wv_identifiable': bool(self.wv_identifiable),
            'cluster': None if self.cluster is None else int(self.cluster),
            'tf': num(self.tf), 'frames': int(self.frames), 'fit_ms': num(self.fit_ms),
        }
        ex = self.extra
        for key in ('singular_values', 'se_log10', 'at_bound'):
            if key in ex:
                out[key] = [num(v) if not isinstance(v, bool) else v for v in ex[key]]
        for key in ('relative_residual', 'cubic_rms', 'body_frame_source'):
            if key in ex:
                out[key] = ex[key] if isinstance(ex[key], str) else (
                    [num(v) for v in ex[key]] if np.ndim(ex[key]) else num(ex[key]))
        if arrays:
            for key in ('t', 'q', 'qd', 'qdd', 'u'):
                out[key] = np.asarray(getattr(self, key)).tolist()
        return out


@functools.lru_cache(maxsize=16)
def _models(action, height, mass, n_points):
    arm = arm_for(action, height, mass)
    return arm, CubicIOC(arm, action, n_points), KKTIOC(arm, action, n_points)


def models(action, height=DEFAULT_HEIGHT_M, mass=DEFAULT_MASS_KG, n_points=N_POINTS):
    """
    Arm model and estimators for an action and subject (built once, cached).

    Parameters
    ----------
    action : {'reach', 'punch'}
        Action (3D arm for reach, planar arm for punch).
    height, mass : float
        Subject body height (m) and mass (kg).
    n_points : int
        Grid size M.

    Returns
    -------
    tuple
        (arm, CubicIOC, KKTIOC).

    """
    if action not in ACTIONS:
        raise FitError(f'unknown action {action!r}; expected one of {list(ACTIONS)}')
    return _models(action, float(height), float(mass), int(n_points))


def _lookup_cluster(action, log_wp, log_wv):
    try:
        from ocr_nodes.core.ocp.clusters import lookup_cluster
    except ImportError:
        return None
    try:
        return lookup_cluster(action, log_wp, log_wv)
    except (OSError, ValueError, KeyError):
        return None


def _time_axis(track, sel):
    """
    Frame times: header stamps (measurement time) unless they agree with the bag times.

    Absolute stamps as float seconds (~1.7e9 s) resolve only ~0.2 us; where they agree
    with the (relative, nanosecond) bag times up to 10 us, the bag times are used.
    """
    times = np.asarray(track.times, dtype=float)[sel]
    stamps = np.asarray(getattr(track, 'stamps', times), dtype=float)
    stamps = stamps[sel] if stamps.shape == np.asarray(track.times).shape else times
    if (stamps.size == times.size and np.all(np.isfinite(stamps))
            and np.all(np.diff(stamps) > 0.0) and np.any(stamps != 0.0)):
        rel = (stamps - stamps[0]) - (times - times[0])
        if np.max(np.abs(rel)) > 1e-5:
            return stamps, stamps - times
    return times, np.zeros_like(times)


def segment_angles(track, action, start=0.0, end=0.0, side='r', up=(0.0, 0.0, 1.0),
                   max_missing=MAX_MISSING):
    """
    Segment a track and compute the joint angles of its frames (steps 1-3).

    Parameters
    ----------
    track : SkeletonTrack
        Track read by :func:`ocr_nodes.core.files.bags.read_skeleton_bag`.
    action : {'reach', 'punch'}
        3D arm (reach) or planar arm (punch).
    start, end : float
        Segment bounds in seconds from the bag start; both 0 = the whole track, end 0 =
        to the end.
    side : {'r', 'l'}
        Arm.
    up : array_like
        Vertical of the tracker frame.
    max_missing : float
        Largest share of frames allowed to miss an arm joint (those frames are dropped).

    Returns
    -------
    t : numpy.ndarray
        (T,) frame times from the segment start, s.
    q : numpy.ndarray
        (T, nq) joint angles.
    tf : float
        Segment duration, s.
    info : dict
        'body_frame_source', 'dropped' (frames without an arm joint), 'points'.

    Raises
    ------
    FitError
        Unknown action, empty segment, too few frames, non-finite samples.

    """
    if action not in ACTIONS:
        raise FitError(f'unknown action {action!r}; expected one of {list(ACTIONS)}')
    start = float(start or 0.0)
    end = float(end or 0.0)
    if not (math.isfinite(start) and math.isfinite(end)) or (end and end <= start):
        raise FitError(f'bad segment [{start}, {end}] s')
    times = np.asarray(track.times, dtype=float)
    sel = times >= start
    if end:
        sel &= times <= end
    idx = np.flatnonzero(sel)
    if idx.size == 0:
        raise FitError(f'segment [{start}, {end or "end"}] s is empty '
                       f'(track covers {times[0] if times.size else 0:.3f}-'
                       f'{times[-1] if times.size else 0:.3f} s, {times.size} frames)')
    try:
        points, frame = arm_points(track, side=side, up=up)
    except (ValueError, KeyError) as exc:
        raise FitError(f'cannot compute the body frame: {exc}') from None
    seg = {k: v[idx] for k, v in points.items()}
    if np.any(np.isinf(np.asarray(track.positions, dtype=float)[idx])):
        raise FitError('infinite joint positions in the segment')
    hand = np.where(np.all(np.isfinite(seg['hand']), axis=1)[:, None], seg['hand'],
                    seg['wrist'])
    arm_pts = np.stack([seg['shoulder'], seg['elbow'], hand], axis=1)     # (T, 3, 3)
    good = np.all(np.isfinite(arm_pts), axis=(1, 2))
    n_bad = int(np.count_nonzero(~good))
    if n_bad > max_missing * idx.size:
        raise FitError(f'{n_bad} of {idx.size} frames miss the {side}_shoulder, '
                       f'{side}_elbow or {side}_hand/{side}_wrist (NaN); at most '
                       f'{max_missing:.0%} may')
    if np.count_nonzero(good) < MIN_FRAMES:
        raise FitError(f'too few frames: {int(np.count_nonzero(good))} usable in the '
                       f'segment, need at least {MIN_FRAMES}')
    t_axis, offset = _time_axis(track, idx)
    t0 = t_axis[0] - (times[idx[0]] - start) if start else t_axis[0]
    if end:
        tf = end - (start if start else times[idx[0]])
    else:
        tf = t_axis[-1] - t0
    keep = idx[good]
    t = t_axis[good] - t0
    if not np.all(np.diff(t) > 0.0):
        raise FitError('frame times are not strictly increasing')
    if not tf > 0.0:
        raise FitError(f'segment duration {tf} s is not positive')
    pts = {k: v[keep] for k, v in points.items()}
    q = arm_angles(pts, action)
    if not np.all(np.isfinite(q)):
        raise FitError('inverse kinematics failed (coincident joints?)')
    return t, q, float(tf), {'body_frame_source': frame.source, 'dropped': n_bad,
                             'points': pts}


def direction_observations(t, q, action, points=None, arm=None):
    """
    Observed segment directions for the direction-space cubic fits.

    Parameters
    ----------
    t : array_like
        (T,) frame times.
    q : array_like
        (T, nq) IK angles (used when ``points`` is None).
    action : {'reach', 'punch'}
        3D arm or planar (x, z) arm.
    points : dict, optional
        Body-frame 'shoulder', 'elbow', 'wrist', 'hand' (T, 3) of the frames.
    arm : Arm3D or Arm2D, optional
        Model (for segment lengths when ``points`` is None).

    Returns
    -------
    list of tuple
        ``(unit vectors (T, d), length (m), 'upper' | 'fore')``.

    """
    from ocr_nodes.core.tracking.ik import segment_directions_2d, segment_directions_3d
    if points is None:
        fun = segment_directions_3d if action == 'reach' else segment_directions_2d
        n_u, n_f, _, _ = fun(q)
        l1 = arm.params.L1 if arm is not None else 1.0
        l2 = arm.params.L2 if arm is not None else 1.0
        return [(n_u, l1, 'upper'), (n_f, l2, 'fore')]
    cols = [0, 1, 2] if action == 'reach' else [0, 2]
    out = []
    pairs = (('shoulder', 'elbow', 'upper'), ('elbow', 'hand', 'fore'),
             ('elbow', 'wrist', 'fore'))
    for a, b, which in pairs:
        v = (np.asarray(points[b], dtype=float) - np.asarray(points[a], dtype=float))[:, cols]
        norm = np.linalg.norm(v, axis=1)
        ok = np.isfinite(norm) & (norm > 1e-6)
        if np.count_nonzero(ok) < MIN_FRAMES:
            continue
        unit = np.full_like(v, np.nan)
        unit[ok] = v[ok] / norm[ok, None]
        out.append((unit, float(np.median(norm[ok])), which))
    return out


def fit_angles(t, q, tf, action, target, height=DEFAULT_HEIGHT_M, mass=DEFAULT_MASS_KG,
               method=DEFAULT_METHOD, n_points=N_POINTS, smoothing='gcv', noise_std=None,
               points=None, ml_options=None):
    """
    Estimate the weights from the frames of a segment (steps 4-6).

    Parameters
    ----------
    t : array_like
        (T,) sample times from the segment start, s.
    q : array_like
        (T, nq) joint angles (3D arm for reach, planar for punch).
    tf : float
        Segment duration, s.
    action : {'reach', 'punch'}
        Cost structure.
    target : array_like
        Target hand position in the body frame, m (3; for punch (x, z) or 3).
    height, mass : float
        Subject (m, kg).
    method : {'ml', 'cubic', 'kkt'}
        Estimator (see :mod:`ocr_nodes.core.ioc`).
    n_points : int
        Grid size M.
    smoothing : {'gcv', 'noise'} or float
        Smoothing parameter rule (:func:`ocr_nodes.core.tracking.smoothing.smooth`).
    noise_std : float, optional
        Joint-angle noise level (rad) for ``smoothing='noise'``.
    points : dict, optional
        Body-frame arm points of the frames (direction observations for the cubic fits);
        without them the directions are computed from ``q``.
    ml_options : dict, optional
        Keyword arguments of :class:`ocr_nodes.core.ioc.ml.MLRefinement`. By default
        ``global_check`` is on for the punch (its terminal joint velocities sit at their
        bounds, on either side, so its forward problem has competing local optima: Table 3.6's
        (10^4, 10^3) is fitted on the wrong branch without the check) and off for the reach
        (one optimum over Table 3.1; the check's multi-start solve would cost ~20 ms).

    Returns
    -------
    FitResult
        With ``fit_ms`` covering this step only.

    """
    from ocr_nodes.core.ioc.diagnostics import make_estimate, ml_diagnostics
    t_start = time.perf_counter()
    if method not in METHODS:
        raise FitError(f'unknown method {method!r}; expected one of {list(METHODS)}')
    arm, cubic, kkt = models(action, height, mass, n_points)
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != arm.nq or q.shape[0] != t.shape[0]:
        raise FitError(f'angles must be (T, {arm.nq}) matching t, got {q.shape}')
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise FitError('non-finite joint angles or times')
    if t.shape[0] < MIN_FRAMES:
        raise FitError(f'too few frames: {t.shape[0]}, need at least {MIN_FRAMES}')
    target = np.asarray(target, dtype=float).ravel()
    if target.size not in (2, 3) or not np.all(np.isfinite(target)):
        raise FitError(f'target must be 3 finite numbers (body frame, m), got {target}')
    if not (math.isfinite(tf) and tf > 0.0):
        raise FitError(f'segment duration must be positive, got {tf}')
    with single_thread():
        try:
            spline = smooth(t, q, lam=smoothing, noise_std=noise_std)
        except ValueError as exc:
            raise FitError(f'smoothing failed: {exc}') from None
        grid = np.linspace(0.0, tf, n_points)
        qg, qdg, qddg = spline(grid, 0), spline(grid, 1), spline(grid, 2)
        ug = np.asarray(arm.f_id_map(n_points)(qg.T, qdg.T, qddg.T)).T
        xg = np.concatenate([qg, qdg], axis=1)
        try:
            kkt_system = kkt.assemble(xg, ug, tf, target)
        except ValueError as exc:
            raise FitError(str(exc)) from None
        extra = {'smoothing_lam': spline.lam.tolist(), 'smoothing_edf': spline.edf.tolist()}
        if method == 'kkt':
            est = kkt.solve(kkt_system)
            res = est.residuals
        else:
            # the cubic of the forward solver's family that best fits the tracked
            # directions (start: angle least squares, down-weighting near-straight frames)
            weights = (np.sin(q[:, 3]) ** 2 + 1e-3) if arm.nq == 4 else None
            init = fit_cubic(t, q, tf=tf, weights=weights)
            dirs = direction_observations(t, q, action, points=points, arm=arm)
            from ocr_nodes.core.tracking.ik import Q_REF_2D, Q_REF_3D
            cfit = canonical_cubic(fit_cubic_directions(t, dirs, tf, init),
                                   Q_REF_3D if arm.nq == 4 else Q_REF_2D)
            est = cubic.estimate(cfit, target)
            extra['linear'] = {'log10_wp': est.log10_wp, 'log10_wv': est.log10_wv}
            extra['active_bounds'] = list(est.extra.get('active_bounds', []))
            extra['cubic_rms'] = cfit.rms.tolist()
            if method == 'ml':
                opts = {'global_check': action == 'punch', **(ml_options or {})}
                fit_ml, psi, info = MLRefinement(cubic, t, dirs, cfit, target,
                                                 **opts).solve([est.w_p, est.w_v])
                if info['failed']:
                    est = _failed(est, 'ml: no forward solution converged')
                else:
                    diag = ml_diagnostics(info['jacobian'], info['residual'], psi,
                                          info['at_bound'])
                    if info.get('globally_optimal') is False:
                        diag['identifiable'] = (False, False)
                    est = make_estimate(psi, {}, diag, 'ml', 0.0)
                    if info.get('globally_optimal') is False:
                        est = dataclasses.replace(est, message=est.message + (
                            '; the fitted motion is only a local optimum of the forward '
                            'problem at these weights'))
                    cfit = fit_ml
                extra['ml'] = {k: v for k, v in info.items()
                               if k not in ('jacobian', 'residual')}
            _, _, lam_of = kkt.reduce(kkt_system)
            psi = np.array([est.w_p, est.w_v])
            res = kkt.block_residuals(kkt_system, psi, lam_of(psi))
            extra.update({'q_cubic': cfit.evaluate(grid)[0], 'z': cfit.z,
                          'q0': cfit.q0, 'qd0': cfit.qd0})
    extra.update({'singular_values': est.singular_values, 'se_log10': est.se_log10,
                  'at_bound': est.at_bound, 'relative_residual': est.relative_residual,
                  't_obs': t, 'q_obs': q})
    cluster = _lookup_cluster(action, est.log10_wp, est.log10_wv)
    fit_ms = (time.perf_counter() - t_start) * 1e3
    return FitResult(
        log10_wp=est.log10_wp, log10_wv=est.log10_wv, residuals=res,
        condition_number=est.condition_number, wp_identifiable=est.wp_identifiable,
        wv_identifiable=est.wv_identifiable, cluster=cluster, tf=float(tf),
        frames=int(t.shape[0]), fit_ms=fit_ms, success=est.success, message=est.message,
        t=grid, q=qg, qd=qdg, qdd=qddg, u=ug, method=method, action=action,
        w_p=est.w_p, w_v=est.w_v, extra=extra)


def _failed(est, message):
    """Copy of an estimate marked failed (the ML refinement found no solution)."""
    return dataclasses.replace(est, success=False, message=message)


def fit_track(track, action, target, height=DEFAULT_HEIGHT_M, mass=DEFAULT_MASS_KG,
              start=0.0, end=0.0, method=DEFAULT_METHOD, side='r', up=(0.0, 0.0, 1.0),
              n_points=N_POINTS, smoothing='gcv', noise_std=None, max_missing=MAX_MISSING,
              ml_options=None):
    """
    Estimate the cost weights of one segmented action in a skeleton track (thesis ch. 3).

    Parameters
    ----------
    track : SkeletonTrack
        From :func:`ocr_nodes.core.files.bags.read_skeleton_bag` (joints r_shoulder, r_elbow,
        r_hand or r_wrist; l_shoulder/neck/torso for the heading).
    action : {'reach', 'punch'}
        Reach (3D arm, eq. (3.11)) or punch (planar arm, eq. (3.12)).
    target : array_like
        Target hand position in the body frame (x forward, y left, z up, origin at the
        shoulder), m.
    height, mass : float
        Subject body height (m) and mass (kg); None/0 = the default subject
        (``DEFAULT_HEIGHT_M``, ``DEFAULT_MASS_KG`` of :mod:`ocr_nodes.core.ioc.defaults`).
    start, end : float
        Segment in seconds from the bag start (both 0 = whole track).
    method : {'ml', 'cubic', 'kkt'}
        Estimator (:mod:`ocr_nodes.core.ioc`): 'ml' (default; the forward-optimal
        trajectory that best fits the tracked arm), 'cubic' (linear stationarity of the
        best-fitting cubic; exact on the forward solver's data, fastest) or 'kkt' (the
        thesis's sec. 3.1).
    side : {'r', 'l'}
        Arm.
    up : array_like
        Tracker vertical.
    n_points : int
        Grid size M of eq. (3.1).
    smoothing : {'gcv', 'noise'} or float
        Smoothing parameter rule.
    noise_std : float, optional
        Joint-angle noise (rad) for ``smoothing='noise'``.
    max_missing : float
        Largest share of frames allowed to miss an arm joint.
    ml_options : dict, optional
        Options of the 'ml' refinement (:class:`ocr_nodes.core.ioc.ml.MLRefinement`).

    Returns
    -------
    FitResult
        Estimate, residuals, identifiability, cluster, timings and processed arrays.

    Raises
    ------
    FitError
        Bad input: unknown action or method, empty segment, too few frames, NaN/inf
        samples, bad target.

    """
    height = float(height or DEFAULT_HEIGHT_M)
    mass = float(mass or DEFAULT_MASS_KG)
    if not (height > 0.0 and mass > 0.0 and math.isfinite(height) and math.isfinite(mass)):
        raise FitError(f'height and mass must be positive, got {height}, {mass}')
    if method not in METHODS:
        raise FitError(f'unknown method {method!r}; expected one of {list(METHODS)}')
    models(action, height, mass, n_points)      # validate + build before timing
    t_start = time.perf_counter()
    with single_thread():
        t, q, tf, info = segment_angles(track, action, start, end, side=side, up=up,
                                        max_missing=max_missing)
    result = fit_angles(t, q, tf, action, target, height=height, mass=mass, method=method,
                        n_points=n_points, smoothing=smoothing, noise_std=noise_std,
                        points=info['points'], ml_options=ml_options)
    extra = dict(result.extra)
    extra['body_frame_source'] = info['body_frame_source']
    extra['dropped_frames'] = info['dropped']
    fit_ms = (time.perf_counter() - t_start) * 1e3
    msg = result.message
    if info['dropped']:
        msg += f'; {info["dropped"]} frames without arm joints dropped'
    return FitResult(**{**result.__dict__, 'fit_ms': fit_ms, 'extra': extra,
                        'message': msg})
