"""
Projection of an observed segment onto the cubic family of the forward solver (sec. 2.1.1).

:func:`fit_cubic` fits the joint angles by least squares; :func:`fit_cubic_directions`
refines the fit in position space, on the observed upper-arm and forearm directions
(tracker noise enters through positions); :func:`canonical_cubic` picks the joint-angle
branch nearest a reference posture.
"""
import math

import numpy as np
from ocr_nodes.core.ocp.solution import CubicFit


# ---------------------------------------------------------------------------------------
# consistent formulation: stationarity of the cubic-parameterised problem (sec. 2.1.1)
# ---------------------------------------------------------------------------------------
def fit_cubic(t, q, tf=None, weights=None):
    """
    Least-squares cubic per joint over a segment (the forward solver's trajectory family).

    Parameters
    ----------
    t : array_like
        (n,) sample times, s, 0 at the start of the segment (samples may start later).
    q : array_like
        (n, nq) joint angles.
    tf : float, optional
        Segment duration (default: the last sample time).
    weights : array_like, optional
        (n,) sample weights.

    Returns
    -------
    CubicFit
        Start state and (b2, b3, t_f).

    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    tf = float(t[-1] if tf is None else tf)
    if not tf > 0.0:
        raise ValueError(f'segment duration must be positive, got {tf}')
    s = t / tf
    vand = np.vander(s, 4, increasing=True)
    if weights is not None:
        sw = np.sqrt(np.asarray(weights, dtype=float))[:, None]
        coef = np.linalg.lstsq(vand * sw, q * sw, rcond=None)[0]
    else:
        coef = np.linalg.lstsq(vand, q, rcond=None)[0]
    rms = np.sqrt(np.mean((q - vand @ coef) ** 2, axis=0))
    z = np.concatenate([coef[2], coef[3], [tf]])
    return CubicFit(q0=coef[0].copy(), qd0=coef[1] / tf, z=z, rms=rms)


def _coef_to_fit(coef, tf, rms):
    return CubicFit(q0=coef[0].copy(), qd0=coef[1] / tf,
                    z=np.concatenate([coef[2], coef[3], [tf]]), rms=rms)


def canonical_cubic(fit, q_ref):
    """
    Describe the same motion with its start angles nearest to a reference posture.

    Adds multiples of 2 pi to each joint's cubic and, for the 3D arm, picks the z-y-x
    Euler branch (thz + pi, pi - thy, thx + pi) whose start is nearer ``q_ref``; both
    describe the same positions, but the forward solver's joint bounds are absolute.

    Parameters
    ----------
    fit : CubicFit
        A cubic (start state and (b2, b3, t_f)).
    q_ref : array_like
        (nq,) reference posture (e.g. the arm hanging: (0, 0, pi/2, 0) or (pi/2, 0)).

    Returns
    -------
    CubicFit
        The equivalent cubic.

    """
    nq = fit.q0.shape[0]
    q_ref = np.asarray(q_ref, dtype=float)
    q0, qd0 = fit.q0.copy(), fit.qd0.copy()
    b2, b3 = fit.z[:nq].copy(), fit.z[nq:2 * nq].copy()
    if nq == 4:
        alt = q0[:3] + np.array([math.pi, 0.0, math.pi])
        alt[1] = math.pi - q0[1]

        def dist(a):
            d = np.angle(np.exp(1j * (a - q_ref[:3])))
            return float(d @ d)

        if dist(alt) < dist(q0[:3]):
            q0[:3] = alt
            qd0[1], b2[1], b3[1] = -qd0[1], -b2[1], -b3[1]
    n_shift = nq - 1 if nq == 4 else nq       # the elbow angle of the 3D arm is not wrapped
    k = np.round((q0[:n_shift] - q_ref[:n_shift]) / (2.0 * math.pi))
    q0[:n_shift] -= 2.0 * math.pi * k
    return CubicFit(q0=q0, qd0=qd0, z=np.concatenate([b2, b3, fit.z[2 * nq:]]), rms=fit.rms)


def direction_function(nq):
    from ocr_nodes.core.tracking.ik import segment_directions_2d, segment_directions_3d
    return segment_directions_3d if nq == 4 else segment_directions_2d


def direction_residuals(vand, coef, dirs, dfun, jac=True):
    """Stacked position-space direction misfits of a cubic and their coefficient Jacobian."""
    nq = coef.shape[1]
    q = vand @ coef
    n_u, n_f, dn_u, dn_f = dfun(q)
    res, jacs = [], []
    for n_obs, length, which in dirs:
        model, dmod = (n_u, dn_u) if which == 'upper' else (n_f, dn_f)
        ok = np.all(np.isfinite(n_obs), axis=1)
        res.append((length * (model - n_obs))[ok].ravel())
        if jac:   # d r / d coef[k, j] = L dn/dq_j * vand[:, k]
            jk = length * dmod[ok][:, :, None, :] * vand[ok][:, None, :, None]
            jacs.append(jk.reshape(-1, 4 * nq))
    r = np.concatenate(res)
    return r, (np.concatenate(jacs) if jac else None)


def fit_cubic_directions(t, dirs, tf, init, max_iter=30, tol=1e-9):
    """
    Maximum-likelihood cubic from tracked segment directions (Levenberg-Marquardt).

    Tracker noise is on joint positions, not on angles: near a straight elbow the upper-arm
    roll, hence all three shoulder angles, are nearly unobservable and angle samples from
    frame-by-frame IK are very noisy there. This fit instead minimises the position-space
    misfit of the cubic's segment directions,

        sum_t sum_s  L_s^2 |n_s(q(t)) - n_obs_s(t)|^2,   s = upper arm, forearm (, wrist),

    with L_s the tracked segment length (so each term is a position error in metres), over
    the cubic coefficients (q0, qd0 t_f, b2, b3) of every joint. The cubic in time carries
    the roll through the near-straight frames.

    Parameters
    ----------
    t : array_like
        (T,) frame times from the segment start, s.
    dirs : list of tuple
        ``(n_obs (T, d), length, which)`` with ``which`` 'upper' or 'fore': observed unit
        vectors (d = 3 for the 3D arm, 2 = (x, z) for the planar arm) and a weight length (m).
    tf : float
        Segment duration, s.
    init : CubicFit
        Starting cubic (e.g. :func:`fit_cubic` of IK angles).
    max_iter : int
        Iteration limit.
    tol : float
        Relative decrease of the cost below which iteration stops.

    Returns
    -------
    CubicFit
        The refined cubic; ``rms`` holds the RMS position misfit (m) per segment term.

    """
    from ocr_nodes.core.tracking.ik import segment_directions_2d, segment_directions_3d
    t = np.asarray(t, dtype=float)
    nq = init.q0.shape[0]
    dfun = segment_directions_3d if nq == 4 else segment_directions_2d
    vand = np.vander(t / tf, 4, increasing=True)                     # (T, 4)
    coef = np.stack([init.q0, init.qd0 * tf, init.z[:nq], init.z[nq:2 * nq]])

    def evaluate(c, jac=True):
        return direction_residuals(vand, c, dirs, dfun, jac)

    r, jmat = evaluate(coef)
    cost = float(r @ r)
    # positions are in metres: a misfit at rounding level (1e-12 m) means an exact fit
    floor = 1e-24 * max(r.size, 1)
    mu = 1e-6
    for _ in range(max_iter):
        if cost <= floor:
            break
        jtj = jmat.T @ jmat
        grad = jmat.T @ r
        scale = np.diag(jtj).copy()
        scale[scale <= 0.0] = 1.0
        improved = False
        for _ in range(12):
            step = np.linalg.solve(jtj + mu * np.diag(scale), -grad)
            trial = coef + step.reshape(4, nq)
            r_t, _ = evaluate(trial, jac=False)
            cost_t = float(r_t @ r_t)
            if cost_t < cost:
                improved = True
                break
            mu *= 10.0
        if not improved:
            break
        rel = (cost - cost_t) / max(cost, 1e-300)
        coef, cost = trial, cost_t
        mu = max(mu / 10.0, 1e-12)
        r, jmat = evaluate(coef)
        if rel < tol:
            break
    rms = []
    q = vand @ coef
    n_u, n_f, _, _ = dfun(q)
    for n_obs, length, which in dirs:
        model = n_u if which == 'upper' else n_f
        ok = np.all(np.isfinite(n_obs), axis=1)
        rms.append(float(np.sqrt(np.mean(np.sum((length * (model - n_obs))[ok] ** 2,
                                                axis=1)))))
    return _coef_to_fit(coef, tf, np.array(rms))
