"""
Fit the cost weights of one movement's joint angles: smoothing -> estimate -> verdict.

The estimation steps of thesis sec. 3.2, after :mod:`ocr_nodes.core.ioc.track` has cut a
movement from a track and computed its joint angles:

4. smoothing and differentiation (:mod:`ocr_nodes.core.tracking.smoothing`) evaluated on the
   M-point grid of eq. (3.1), torques by inverse dynamics (eq. (A.17) / (B.3));
5. estimation (:mod:`ocr_nodes.core.ioc`): ``method='cubic'`` projects the segment onto
   the forward solver's cubic family and solves its stationarity conditions;
   ``method='ml'`` (default) refines that estimate to the forward-optimal trajectory that
   fits the tracked segment directions best (:mod:`ocr_nodes.core.ioc.ml`);
   ``method='kkt'`` solves the thesis's discrete KKT conditions (3.8)-(3.10) on the
   smoothed grid data. Every method reports the residual blocks of eqs. (3.3)-(3.6) of the
   smoothed grid data at the estimate (so the methods are comparable);
6. the verdict (:func:`judge`): a weight at a bound, an unconverged refinement or a large
   relative residual make the fit a failure, with the reasons;
7. the estimate is placed on a cluster map built for its subject, start and target
   (:func:`ocr_nodes.core.ocp.clusters.cluster_of_fit`), when there is one.

Models and estimators are built once per (action, H, m, M) and cached; fits that share
them run one at a time (threads of the estimator node), so concurrent requests get the
answers they would get alone.
"""
import dataclasses
from dataclasses import dataclass, field
import functools
import math
import threading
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
from ocr_nodes.core.ocp.clusters import cluster_of_fit
from ocr_nodes.core.tracking.smoothing import smooth


ACTIONS = ('reach', 'punch')
#: fewest frames a segment may have (a cubic per joint has 4 coefficients)
MIN_FRAMES = 6
#: largest share of frames that may miss an arm joint (they are dropped)
MAX_MISSING = 0.2
#: largest relative residual of a fit that counts as an explanation of the motion (the
#: misfit over the motion's own scale, see :attr:`IOCEstimate.relative_residual`)
MAX_RELATIVE_RESIDUAL = 0.25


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
        Cluster of the estimate on a map built for its subject, start and target (None
        without one: ``extra['cluster_map']`` says why).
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
    segment : dict
        The movement fitted (:func:`ocr_nodes.core.ioc.track.fit_track`): 'start_s',
        'end_s' (s from the bag start), 'tf', 'frames', 'movement' (its index in
        ``movements``; None for a whole window), 'kind', 'ended_by', 'torso_turn_deg',
        'punch_plane_deg'; empty for a fit of given joint angles.
    movements : tuple of dict
        Every movement found in the window (``Movement.to_dict``).
    subject : dict
        The subject model (``TrackedSubject.to_dict``).
    warnings : tuple of str
        What the fit assumed that the data do not quite show (subject, torso, plane).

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
    segment: dict = field(default_factory=dict)
    movements: tuple = ()
    subject: dict = field(default_factory=dict)
    warnings: tuple = ()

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
            'segment': {k: (num(v) if isinstance(v, float) else v)
                        for k, v in self.segment.items()},
            'movements': list(self.movements), 'subject': dict(self.subject),
            'warnings': list(self.warnings),
        }
        if 'ml' in self.extra:
            ml = self.extra['ml']
            out['ml'] = {'converged': bool(ml.get('converged')), 'solves': ml.get('solves'),
                         'iterations': ml.get('iterations'), 'restarts': ml.get('restarts'),
                         'at_bound': list(ml.get('at_bound', ())),
                         'misfit_rms_m': num(ml.get('misfit_rms', math.nan)),
                         'misfit_floor_m': num(ml.get('misfit_floor', math.nan)),
                         'onset_shift_s': num(ml.get('onset_shift_s', 0.0)),
                         'onset_at_bound': ml.get('onset_at_bound', ''),
                         'globally_optimal': ml.get('globally_optimal')}
            if 'profile' in ml:
                # the likelihood-ratio check: the misfit's rise (chi-square units) with
                # each weight moved 0.5 decade down / up and the rest refitted
                out['ml']['profile_rise'] = {k: [num(v) for v in ml['profile'][k]]
                                             for k in ('w_p', 'w_v')}
        ex = self.extra
        for key in ('singular_values', 'se_log10', 'at_bound'):
            if key in ex:
                out[key] = [num(v) if not isinstance(v, bool) else v for v in ex[key]]
        for key in ('relative_residual', 'cubic_rms', 'body_frame_source', 'cluster_map'):
            if key in ex:
                out[key] = ex[key] if isinstance(ex[key], str) else (
                    [num(v) for v in ex[key]] if np.ndim(ex[key]) else num(ex[key]))
        if arrays:
            for key in ('t', 'q', 'qd', 'qdd', 'u'):
                out[key] = np.asarray(getattr(self, key)).tolist()
        return out


#: building models (CasADi code generation and compilation) happens one at a time
_BUILD_LOCK = threading.Lock()


@functools.lru_cache(maxsize=16)
def _models(action, height, mass, n_points):
    arm = arm_for(action, height, mass)
    # the estimators and their forward solvers keep work memory: one fit at a time uses them
    return arm, CubicIOC(arm, action), KKTIOC(arm, action, n_points), \
        threading.Lock()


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
    return _model_entry(action, height, mass, n_points)[:3]


def _model_entry(action, height, mass, n_points):
    """Return the cached (arm, CubicIOC, KKTIOC, lock) of a subject, built once."""
    if action not in ACTIONS:
        raise FitError(f'unknown action {action!r}; expected one of {list(ACTIONS)}')
    with _BUILD_LOCK:
        return _models(action, float(height), float(mass), int(n_points))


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
               points=None, ml_options=None, build_map=False):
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
    build_map : bool
        When no cluster map applies to the fit's subject, start and target, build one (a
        coarse weight sweep, cached: seconds the first time;
        :func:`ocr_nodes.core.ocp.clusters.cluster_of_fit`).

    Returns
    -------
    FitResult
        With ``fit_ms`` covering this step only.

    """
    from ocr_nodes.core.ioc.diagnostics import make_estimate, ml_diagnostics
    t_start = time.perf_counter()
    if method not in METHODS:
        raise FitError(f'unknown method {method!r}; expected one of {list(METHODS)}')
    arm, cubic, kkt, lock = _model_entry(action, height, mass, n_points)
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
    with lock, single_thread():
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
                refinement = MLRefinement(cubic, t, dirs, cfit, target, **opts)
                fit_ml, psi, info = refinement.solve([est.w_p, est.w_v])
                if info['failed']:
                    est = _failed(est, 'ml: no forward solution converged')
                else:
                    # how long the forward model takes at the estimate from the start state
                    # of the free cubic of the tracked directions (the fit moves the start
                    # state too, and can buy the movement's duration with it and with
                    # weights at their bounds; the splined angles themselves are no start
                    # near the hanging arm, where the shoulder's angles are singular)
                    info['model_tf'] = refinement.duration_from(np.r_[cfit.q0, cfit.qd0],
                                                                psi, fit_ml)
                    diag = ml_diagnostics(info['jacobian'], info['residual'], psi,
                                          info['at_bound'], info['relative_residual'])
                    if info.get('globally_optimal') is False:
                        diag['identifiable'] = (False, False)
                    if (not ml_failures(info) and any(diag['identifiable'])
                            and info['relative_residual'] <= MAX_RELATIVE_RESIDUAL):
                        # a fit that passes the other tests: its weights are determined
                        # only if the misfit says so away from the estimate too
                        info['profile'] = refinement.profile({
                            'theta': np.log(psi), 'q0': fit_ml.q0, 'qd0': fit_ml.qd0,
                            'delta': info['onset_shift_s'], 'z': fit_ml.z,
                            'residual': info['residual']},
                            weights=tuple(j for j in range(2) if diag['identifiable'][j]))
                        diag['identifiable'] = tuple(
                            a and b for a, b in zip(diag['identifiable'],
                                                    info['profile']['identifiable']))
                    est = make_estimate(psi, {}, diag, 'ml', 0.0)
                    est = dataclasses.replace(est, message=est.message + (
                        f"; {info['solves']} forward solves, "
                        + ('converged' if info['converged'] else 'not converged')))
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
            # the plan on the segment's clock (the fitted plan starts at its onset)
            onset = extra.get('ml', {}).get('onset_shift_s', 0.0)
            extra.update({'q_cubic': cfit.evaluate(np.clip(grid - onset, 0.0, None))[0],
                          'z': cfit.z,
                          'q0': cfit.q0, 'qd0': cfit.qd0})
    extra.update({'singular_values': est.singular_values, 'se_log10': est.se_log10,
                  'at_bound': est.at_bound, 'relative_residual': est.relative_residual,
                  't_obs': t, 'q_obs': q})
    success, reasons = judge(est, extra.get('ml'))
    message = '; '.join([est.message] + [r for r in reasons if r != est.message])
    if 'q0' in extra:
        start = np.r_[extra['q0'], extra['qd0']]
    else:
        start = np.r_[qg[0], qdg[0]]
    cluster, extra['cluster_map'] = cluster_of_fit(action, est.log10_wp, est.log10_wv,
                                                   height, mass, start, target,
                                                   build=build_map)
    fit_ms = (time.perf_counter() - t_start) * 1e3
    return FitResult(
        log10_wp=est.log10_wp, log10_wv=est.log10_wv, residuals=res,
        condition_number=est.condition_number, wp_identifiable=est.wp_identifiable,
        wv_identifiable=est.wv_identifiable, cluster=cluster, tf=float(tf),
        frames=int(t.shape[0]), fit_ms=fit_ms, success=success, message=message,
        t=grid, q=qg, qd=qdg, qdd=qddg, u=ug, method=method, action=action,
        w_p=est.w_p, w_v=est.w_v, extra=extra)


def ml_failures(ml_info):
    """
    Return the reasons the 'ml' refinement's own report gives for a failed fit (judge).

    Parameters
    ----------
    ml_info : dict
        The report of :meth:`MLRefinement.solve`.

    Returns
    -------
    list of str
        A weight at a bound of its search, the onset at a bound of its range, no
        convergence; empty when none.

    """
    reasons = []
    for name, side in zip(('w_p', 'w_v'), ml_info.get('at_bound', ('', ''))):
        if side:
            reasons.append(f'{name} at its {side} bound: the motion does not determine it')
    side = ml_info.get('onset_at_bound')
    if side:
        shift = float(ml_info.get('onset_shift_s', 0.0))
        reasons.append(f"the plan's onset at its {side} bound ({shift:+.2f} s from the "
                       'onset found on the hand speed): the movement '
                       + ('starts more slowly than the model plans can'
                          if side == 'upper' else 'was under way before the segment')
                       + ', and the estimate depends on that bound')
    if not ml_info.get('failed') and not ml_info.get('converged'):
        reasons.append(f"ml did not converge ({ml_info.get('iterations')} iterations, "
                       f"{ml_info.get('solves')} forward solves)")
    return reasons


def judge(est, ml_info=None):
    """
    Whether an estimate explains the motion, and the reasons when it does not.

    A fit fails when the estimator found no solution, a weight sits at a bound of its
    search (the motion does not determine it there: e.g. w_p at its upper bound when the
    hand ends on the target, where any larger w_p fits as well), the plan's onset ran to a
    bound of its range (the estimate then depends on that range, not on the motion: a
    movement that starts more slowly than the model's plan can), the maximum-likelihood
    refinement stopped before converging, or the relative residual exceeds
    ``MAX_RELATIVE_RESIDUAL``.

    Parameters
    ----------
    est : IOCEstimate
        The estimate.
    ml_info : dict, optional
        The refinement's report (:meth:`MLRefinement.solve`) for the 'ml' method.

    Returns
    -------
    tuple
        (success bool, list of str reasons).

    """
    reasons = [] if est.success else [est.message]
    if ml_info is not None:
        reasons += ml_failures(ml_info)
    else:
        for name, at in zip(('w_p', 'w_v'), est.at_bound):
            if at:
                reasons.append(f'{name} at its bound 0: the motion does not determine it')
    rel = float(est.relative_residual)
    if not rel <= MAX_RELATIVE_RESIDUAL:
        reasons.append(f'relative residual {rel:.2f} above {MAX_RELATIVE_RESIDUAL}: the '
                       f'model does not explain the motion')
    return not reasons, reasons


def failed_result(action, method, message, **fields):
    """
    Return a FitResult that reports a fit that could not be made (NaN weights).

    Parameters
    ----------
    action, method : str
        What was asked for.
    message : str
        Why it failed.
    **fields
        Other FitResult fields to set (e.g. ``segment``, ``movements``, ``subject``).

    Returns
    -------
    FitResult

    """
    nan, empty = math.nan, np.zeros((0, 0))
    base = {'log10_wp': nan, 'log10_wv': nan, 'residuals': {}, 'condition_number': nan,
            'wp_identifiable': False, 'wv_identifiable': False, 'cluster': None, 'tf': nan,
            'frames': 0, 'fit_ms': 0.0, 'success': False, 'message': message,
            't': np.zeros(0), 'q': empty, 'qd': empty, 'qdd': empty, 'u': empty,
            'method': method, 'action': action, 'w_p': nan, 'w_v': nan}
    base.update(fields)
    return FitResult(**base)


def _failed(est, message):
    """Copy of an estimate marked failed (the ML refinement found no solution)."""
    return dataclasses.replace(est, success=False, message=message)
