"""
Closed-form inverse kinematics of the 3D arm (appendix A) and the planar arm (appendix B).

3D arm, q = (thz, thy, thx, the), eq. (A.1). The hand is e = R1 ([0, -L1, 0] +
Rz(the) [0, -L2, 0]) with R1 = Rz(thz) Ry(thy) Rx(thx) (eqs. (A.4)-(A.5)), so in the
upper-arm frame the upper arm is -y, the elbow axis z and the forearm direction
(sin the, -cos the, 0). From body-frame shoulder S, elbow E and hand (or wrist) H:

* upper-arm direction n_u = (E - S)/|E - S| = -R1 e_y            (2 dof)
* elbow angle the = atan2(|n_u x n_f|, n_u . n_f), n_f = (H - E)/|H - E|   (1 dof)
* forearm plane: R1 e_x = (n_f - cos(the) n_u) / sin(the)          (1 dof)

which fixes R1 = [R1 e_x, -n_u, R1 e_x x (-n_u)]; the shoulder angles are its z-y-x Euler
angles. Singularities and ambiguities, and how they are resolved:

* Straight arm (sin the < ``straight_tol``): the roll of the upper arm about its own axis is
  unobservable; R1 e_x is interpolated in time between the nearest frames before and after
  where it is observed (carried over from one side at the ends of the track), and
  re-orthogonalised to the current n_u.
* Gimbal lock of the z-y-x angles (cos thy < ``gimbal_tol``): thz is carried over from the
  previous frame and thx solved for.
* Every posture has four angle sets: the two z-y-x Euler branches (thz + pi, pi - thy,
  thx + pi) and the elbow mirror (R1 Ry(pi), -the). The mirror (a hyperextended elbow) is
  only considered with ``hyperextension=True``. Frame by frame the set nearest to the
  previous frame (the first frame: nearest ``q_ref``) is chosen, and angles are unwrapped
  (shifted by multiples of 2 pi) for continuity, so a trajectory is continuous through
  +-pi (and, with ``hyperextension``, through a straightening elbow).

Only directions are used, so the result does not depend on the tracked segment lengths;
``fk(ik(points))`` reproduces the points exactly when the segment lengths equal the model's.

Planar arm, q = (th1, th2), eq. (B.1): e = (-L1 cos th1 - L2 cos(th1 + th2),
-L1 sin th1 - L2 sin(th1 + th2)) in the sagittal (x, z) plane, so th1 = atan2(-u_z, -u_x)
and th1 + th2 = atan2(-f_z, -f_x) of the upper-arm and forearm vectors projected onto it.
"""
import math

import numpy as np

#: default reference posture: arm hanging at the side, elbow slightly flexed (rad)
Q_REF_3D = (0.0, 0.0, 0.5 * math.pi, 0.1)
#: planar arm hanging (th1 = pi/2 puts the upper arm along -z, eq. (B.1))
Q_REF_2D = (0.5 * math.pi, 0.0)
#: sin(the) below which the upper-arm roll counts as unobservable (about 1 degree)
STRAIGHT_TOL = 0.0175
#: cos(thy) below which the z-y-x angles count as gimbal-locked
GIMBAL_TOL = 1e-6

_TWO_PI = 2.0 * math.pi


def _as_frames(*arrays):
    out = [np.asarray(a, dtype=float) for a in arrays]
    single = out[0].ndim == 1
    out = [np.atleast_2d(a) for a in out]
    shapes = {a.shape for a in out}
    if len(shapes) != 1 or out[0].shape[-1] != 3 or out[0].ndim != 2:
        raise ValueError(f'points must all be (T, 3) or (3,), got {sorted(shapes)}')
    return out, single


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid='ignore', divide='ignore'):
        return v / n


def _near(angle, ref):
    """Shift ``angle`` by a multiple of 2 pi to lie within pi of ``ref``."""
    return angle - _TWO_PI * math.floor((angle - ref) / _TWO_PI + 0.5)


def _euler_zyx(rot):
    """z-y-x angles (a, b, c) with rot = Rz(a) Ry(b) Rx(c); b in [-pi/2, pi/2]."""
    b = np.arctan2(-rot[:, 2, 0], np.hypot(rot[:, 0, 0], rot[:, 1, 0]))
    a = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    c = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    return a, b, c


def _x_given_zy(rot, a, b):
    """Return thx solving Rx(c) = Ry(b)^T Rz(a)^T rot (used at gimbal lock)."""
    ca_, sa = math.cos(a), math.sin(a)
    cb, sb = math.cos(b), math.sin(b)
    rz_t = np.array([[ca_, sa, 0.0], [-sa, ca_, 0.0], [0.0, 0.0, 1.0]])
    ry_t = np.array([[cb, 0.0, -sb], [0.0, 1.0, 0.0], [sb, 0.0, cb]])
    m = ry_t @ rz_t @ rot
    return math.atan2(m[2, 1], m[2, 2])


def _angle_sets(a, b, c, rot, locked, prev):
    """
    Return the two z-y-x angle sets (thz, thy, thx) of one shoulder rotation.

    (a, b, c) and (a + pi, pi - b, c + pi); at gimbal lock thz is carried over from
    ``prev`` and thx solved for, for thy = b and pi - b (``rot`` is needed only then).
    """
    if locked:
        return [(prev[0], bb, _x_given_zy(rot, prev[0], bb)) for bb in (b, math.pi - b)]
    return [(a, b, c), (a + math.pi, math.pi - b, c + math.pi)]


def _nearest_set(candidates, prev):
    """Return the (thz, thy, thx, the) candidate nearest ``prev``, unwrapped to it (first wins)."""
    best, best_d = None, math.inf
    for aa, bb, cc, el in candidates:
        cand = (_near(aa, prev[0]), _near(bb, prev[1]), _near(cc, prev[2]), el)
        d = sum((x - y) ** 2 for x, y in zip(cand, prev))
        if d < best_d:
            best, best_d = cand, d
    return best


def _fill_roll(rx, n_u, observed):
    """Forearm-plane axis R1 e_x at straight-arm frames from the nearest observed frame."""
    n = rx.shape[0]
    out = rx.copy()
    missing = ~observed
    if not np.any(missing):
        return out
    idx = np.flatnonzero(observed)
    if idx.size:
        frames = np.arange(n)
        prev = np.searchsorted(idx, frames, side='right') - 1
        nxt = np.clip(prev + 1, 0, idx.size - 1)
        has_prev = prev >= 0
        i_prev = idx[np.clip(prev, 0, None)]
        i_next = idx[np.where(has_prev, np.clip(prev + 1, 0, idx.size - 1), nxt)]
        has_next = i_next > np.arange(n)
        a = rx[np.where(has_prev, i_prev, i_next)]
        b = rx[i_next]
        # both sides observed: interpolate in time (the elbow may pass through straight,
        # flipping the measured axis: align the later one with the earlier one first)
        b = np.where(np.einsum('ti,ti->t', a, b)[:, None] < 0.0, -b, b)
        span = np.maximum(i_next - i_prev, 1)
        w = np.where(has_prev & has_next, (frames - i_prev) / span, 0.0)[:, None]
        cand = (1.0 - w) * a + w * b
    else:
        cand = np.broadcast_to(np.array([1.0, 0.0, 0.0]), rx.shape)
    cand = cand - np.einsum('ti,ti->t', cand, n_u)[:, None] * n_u
    bad = np.linalg.norm(cand, axis=-1) < 1e-6
    if np.any(bad):   # carried axis parallel to the upper arm: any perpendicular will do
        for trial in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])):
            alt = trial - (n_u[bad] @ trial)[:, None] * n_u[bad]
            ok = np.linalg.norm(alt, axis=-1) > 1e-6
            sel = np.flatnonzero(bad)[ok]
            cand[sel] = alt[ok]
            bad[sel] = False
    out[missing] = _unit(cand)[missing]
    return out


def ik_arm3d(shoulder, elbow, hand, straight_tol=STRAIGHT_TOL, gimbal_tol=GIMBAL_TOL,
             q_ref=Q_REF_3D, hyperextension=False):
    """
    Joint angles of the 3D arm from shoulder, elbow and hand points (closed form).

    Parameters
    ----------
    shoulder, elbow, hand : array_like
        (T, 3) or (3,) body-frame positions (m); frames in time order. ``hand`` may be the
        wrist: only the forearm direction is used.
    straight_tol : float
        sin(the) below which the upper-arm roll is carried over from the nearest frame where
        the elbow is bent (the roll is unobservable at a straight arm).
    gimbal_tol : float
        cos(thy) below which thz is carried over from the previous frame.
    q_ref : array_like, shape (4,)
        Posture the first frame's angles are chosen nearest to (default: hanging arm).
    hyperextension : bool
        Also consider the elbow-mirrored angle sets (the < 0), so that a trajectory may
        pass through a straight elbow into negative angles. Off by default: a human elbow
        does not hyperextend, and with tracker noise near a straight arm the mirrored set
        is picked by chance.

    Returns
    -------
    numpy.ndarray
        (T, 4) or (4,) angles (thz, thy, thx, the), eq. (A.1), continuous in time; NaN rows
        where a point is missing or two points coincide.

    """
    (s, e, h), single = _as_frames(shoulder, elbow, hand)
    n = s.shape[0]
    n_u = _unit(e - s)
    n_f = _unit(h - e)
    valid = np.all(np.isfinite(n_u), axis=1) & np.all(np.isfinite(n_f), axis=1)
    q = np.full((n, 4), np.nan)
    if not np.any(valid):
        return q[0] if single else q
    n_u, n_f = n_u[valid], n_f[valid]
    cos_e = np.clip(np.einsum('ti,ti->t', n_u, n_f), -1.0, 1.0)
    perp = n_f - cos_e[:, None] * n_u
    sin_e = np.linalg.norm(perp, axis=1)
    the = np.arctan2(sin_e, cos_e)
    observed = sin_e >= max(float(straight_tol), 1e-12)
    rx = np.zeros_like(perp)
    rx[observed] = perp[observed] / sin_e[observed, None]
    rx = _fill_roll(rx, n_u, observed)
    ry = -n_u
    rz = np.cross(rx, ry)
    rot = np.stack([rx, ry, rz], axis=-1)
    mirror = rot * np.array([-1.0, 1.0, -1.0])    # R1 Ry(pi): the elbow-mirrored posture
    cands = []
    families = ((rot, 1.0), (mirror, -1.0)) if hyperextension else ((rot, 1.0),)
    for r_mat, sign in families:
        a, b, c = _euler_zyx(r_mat)
        cands.append((a, b, c, sign * the, r_mat))
    locked = np.hypot(rot[:, 0, 0], rot[:, 1, 0]) < gimbal_tol
    prev = [float(v) for v in q_ref]
    out = np.empty((n_u.shape[0], 4))
    for t in range(n_u.shape[0]):
        best = _nearest_set([(*angles, float(el[t])) for a, b, c, el, r_mat in cands
                             for angles in _angle_sets(float(a[t]), float(b[t]), float(c[t]),
                                                       r_mat[t], locked[t], prev)], prev)
        out[t] = best
        prev = list(best)
    q[valid] = out
    return q[0] if single else q


def cross3(u, v):
    """Cross product of two 3-vectors given as sequences of floats (a tuple)."""
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def dot3(u, v):
    """Dot product of two 3-vectors given as sequences of floats."""
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def unit3(v):
    """``v / |v|`` as a tuple, None when |v| is 0 or not finite."""
    n = math.sqrt(dot3(v, v))
    if not (n > 0.0 and math.isfinite(n)):
        return None
    return (v[0] / n, v[1] / n, v[2] / n)


def ik_arm3d_frame(elbow, hand, q_prev=Q_REF_3D):
    """
    :func:`ik_arm3d` of one frame, shoulder at the origin: the online ingest's form.

    The same closed form and the same choice among the angle sets (nearest ``q_prev``,
    unwrapped to it; no hyperextension), in plain floating point, so that one frame costs
    microseconds instead of the batch function's numpy overhead. At a straight arm the
    upper-arm roll has no neighbouring frame to come from: as :func:`ik_arm3d` on a
    one-frame track, the forearm-plane axis is the body's x made perpendicular to the
    upper arm. ``test_ik`` checks it against :func:`ik_arm3d` frame by frame.

    Parameters
    ----------
    elbow, hand : sequence of 3 floats
        Body-frame elbow and hand (or wrist) relative to the shoulder (m).
    q_prev : sequence of 4 floats
        The previous frame's angles (the first frame: the reference posture).

    Returns
    -------
    tuple of 4 floats or None
        (thz, thy, thx, the), eq. (A.1); None when two points coincide or are not finite.

    """
    n_u = unit3(elbow)
    n_f = unit3((hand[0] - elbow[0], hand[1] - elbow[1], hand[2] - elbow[2]))
    if n_u is None or n_f is None:
        return None
    cos_e = min(max(dot3(n_u, n_f), -1.0), 1.0)
    perp = tuple(f - cos_e * u for f, u in zip(n_f, n_u))
    sin_e = math.sqrt(dot3(perp, perp))
    the = math.atan2(sin_e, cos_e)
    if sin_e >= STRAIGHT_TOL:
        rx = (perp[0] / sin_e, perp[1] / sin_e, perp[2] / sin_e)
    else:   # straight arm: the roll is unobservable (see _fill_roll)
        rx = None
        for trial in ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)):
            d = dot3(n_u, trial)
            alt = tuple(t - d * u for t, u in zip(trial, n_u))
            if math.sqrt(dot3(alt, alt)) > 1e-6:
                rx = unit3(alt)
                break
    ry = (-n_u[0], -n_u[1], -n_u[2])
    rz = cross3(rx, ry)
    horizontal = math.hypot(rx[0], rx[1])
    a, b = math.atan2(rx[1], rx[0]), math.atan2(-rx[2], horizontal)
    c = math.atan2(ry[2], rz[2])
    prev = [float(v) for v in q_prev]
    locked = horizontal < GIMBAL_TOL
    rot = np.array([rx, ry, rz]).T if locked else None
    return _nearest_set([(*angles, the) for angles in _angle_sets(a, b, c, rot, locked, prev)],
                        prev)


def ik_arm2d(shoulder, elbow, hand, q_ref=Q_REF_2D):
    """
    Joint angles of the planar arm (appendix B) from body-frame arm points.

    Parameters
    ----------
    shoulder, elbow, hand : array_like
        (T, 3) or (3,) body-frame positions (m), x forward, z up; the y coordinate is
        ignored (projection onto the sagittal plane of Fig. 2.11).
    q_ref : array_like, shape (2,)
        Posture the first frame is chosen nearest to (default: arm hanging, th1 = pi/2).

    Returns
    -------
    numpy.ndarray
        (T, 2) or (2,) angles (th1, th2) of eq. (B.1), unwrapped over time; NaN where a
        point is missing or a projected segment has zero length.

    """
    (s, e, h), single = _as_frames(shoulder, elbow, hand)
    u = (e - s)[:, [0, 2]]
    f = (h - e)[:, [0, 2]]
    ok = (np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(f), axis=1)
          & (np.linalg.norm(u, axis=1) > 1e-9) & (np.linalg.norm(f, axis=1) > 1e-9))
    q = np.full((s.shape[0], 2), np.nan)
    if np.any(ok):
        th1 = np.arctan2(-u[ok, 1], -u[ok, 0])
        phi = np.arctan2(-f[ok, 1], -f[ok, 0])
        th2 = np.angle(np.exp(1j * (phi - th1)))
        ref = np.asarray(q_ref, dtype=float)
        th1[0] = _near(float(th1[0]), float(ref[0]))
        th2[0] = _near(float(th2[0]), float(ref[1]))
        q[ok] = np.stack([np.unwrap(th1), np.unwrap(th2)], axis=1)
    return q[0] if single else q


def arm_angles(points, action, **kwargs):
    """
    Joint angles of the model used for an action (3D arm for reach, planar for punch).

    Parameters
    ----------
    points : dict
        'shoulder', 'elbow', 'hand' (and optionally 'wrist') -> (T, 3) body-frame points
        (:func:`ocr_nodes.core.tracking.bodyframe.arm_points`). Where the hand is missing the wrist
        gives the forearm direction.
    action : {'reach', 'punch'}
        Selects :func:`ik_arm3d` or :func:`ik_arm2d`.
    **kwargs
        Passed on to the IK function.

    Returns
    -------
    numpy.ndarray
        (T, 4) or (T, 2) joint angles.

    """
    hand = np.asarray(points['hand'], dtype=float)
    if 'wrist' in points:
        wrist = np.asarray(points['wrist'], dtype=float)
        missing = ~np.all(np.isfinite(hand), axis=-1)
        if np.any(missing):
            hand = hand.copy()
            hand[missing] = wrist[missing]
    if action == 'reach':
        return ik_arm3d(points['shoulder'], points['elbow'], hand, **kwargs)
    if action == 'punch':
        return ik_arm2d(points['shoulder'], points['elbow'], hand, **kwargs)
    raise ValueError(f"unknown action {action!r}; expected 'reach' or 'punch'")


def _rot_zyx(cz, sz, cy, sy, cx, sx):
    """R1 = Rz(thz) Ry(thy) Rx(thx) from the angles' cosines and sines (T,), shape (T, 3, 3)."""
    rot = np.empty(cz.shape + (3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 0, 2] = cz * cy, cz * sy * sx - sz * cx, \
        cz * sy * cx + sz * sx
    rot[:, 1, 0], rot[:, 1, 1], rot[:, 1, 2] = sz * cy, sz * sy * sx + cz * cx, \
        sz * sy * cx - cz * sx
    rot[:, 2, 0], rot[:, 2, 1], rot[:, 2, 2] = -sy, cy * sx, cy * cx
    return rot


def _cross(a, b):
    """Return a x b over the last axis: numpy.cross's arithmetic, without its dispatch."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def segment_directions_3d(q, derivatives=True):
    """
    Upper-arm and forearm unit vectors of the 3D arm and their joint-angle Jacobians.

    Parameters
    ----------
    q : array_like
        (T, 4) angles (thz, thy, thx, the), eq. (A.1).
    derivatives : bool
        Also the Jacobians (else None in their place).

    Returns
    -------
    n_u, n_f : numpy.ndarray
        (T, 3) directions shoulder -> elbow and elbow -> hand (eq. (A.4) without lengths).
    dn_u, dn_f : numpy.ndarray
        (T, 3, 4) their derivatives with respect to q: column j is a_j x n for the joint
        axes a_j (z, Rz y, Rz Ry x at the shoulder; R1 z at the elbow).

    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    cos, sin = np.cos(q), np.sin(q)
    cz, cy, sz, sy = cos[:, 0], cos[:, 1], sin[:, 0], sin[:, 1]
    rot = _rot_zyx(cz, sz, cy, sy, cos[:, 2], sin[:, 2])
    n_u = -rot[:, :, 1]
    ce, se = cos[:, 3], sin[:, 3]
    n_f = se[:, None] * rot[:, :, 0] - ce[:, None] * rot[:, :, 1]
    if not derivatives:
        return n_u, n_f, None, None
    axes = np.zeros((q.shape[0], 4, 3))                             # (T, 4, 3)
    axes[:, 0, 2] = 1.0
    axes[:, 1, 0], axes[:, 1, 1] = -sz, cz
    axes[:, 2, 0], axes[:, 2, 1], axes[:, 2, 2] = cz * cy, sz * cy, -sy
    axes[:, 3] = rot[:, :, 2]
    dn_u = _cross(axes[:, :3], n_u[:, None, :])                     # (T, 3, 3)
    dn_u = np.concatenate([np.swapaxes(dn_u, 1, 2), np.zeros((q.shape[0], 3, 1))], axis=2)
    dn_f = np.swapaxes(_cross(axes, n_f[:, None, :]), 1, 2)         # (T, 3, 4)
    return n_u, n_f, dn_u, dn_f


def segment_directions_2d(q, derivatives=True):
    """
    Upper-arm and forearm unit vectors of the planar arm, eq. (B.1), and their Jacobians.

    Parameters
    ----------
    q : array_like
        (T, 2) angles (th1, th2).
    derivatives : bool
        Also the Jacobians (else None in their place).

    Returns
    -------
    n_u, n_f : numpy.ndarray
        (T, 2) (x, z) directions shoulder -> elbow and elbow -> hand.
    dn_u, dn_f : numpy.ndarray
        (T, 2, 2) derivatives with respect to (th1, th2).

    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    th1, phi = q[:, 0], q[:, 0] + q[:, 1]
    n_u = np.stack([-np.cos(th1), -np.sin(th1)], axis=-1)
    n_f = np.stack([-np.cos(phi), -np.sin(phi)], axis=-1)
    if not derivatives:
        return n_u, n_f, None, None
    d_u = np.stack([np.sin(th1), -np.cos(th1)], axis=-1)
    d_f = np.stack([np.sin(phi), -np.cos(phi)], axis=-1)
    dn_u = np.stack([d_u, np.zeros_like(d_u)], axis=-1)
    dn_f = np.stack([d_f, d_f], axis=-1)
    return n_u, n_f, dn_u, dn_f
