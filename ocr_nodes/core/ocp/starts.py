"""
Starting points of the forward solves (sec. 2.1.1): closed-form postures and random starts.

The free-final-time problem has local optima (the punch's terminal joint velocities sit at
their bounds on either side), so a solve is started from several decision vectors z =
(q_f, qd_f, log tf): postures part of the way to a closed-form inverse-kinematics posture at
the target, for the punch also fast final velocities and swings, and optionally the
thesis's random initialisations.
"""
import numpy as np


#: duration of the standard starting guesses, s
DEFAULT_TF_GUESS = 0.8


def inverse_kinematics(ocp, target, q_near):
    """
    Closed-form joint angles that put the hand at a target (elbow flexed).

    3D arm: the elbow angle follows from |c|^2 = L1^2 + L2^2 + 2 L1 L2 cos(the)
    (the in [0, pi), the target pulled inside the reachable shell); the elbow is put
    at the lowest point of its circle (the swivel nearest the hanging arm's plane),
    R1 = Rz Ry Rx is fixed by the upper-arm direction -R1 e_y and the elbow axis
    R1 e_z (eq. (A.4)), and its z-y-x Euler angles are taken on the branch, and
    2 pi shift, nearest ``q_near``. Planar arm: th2 in [0, pi) from the same cosine
    rule and th1 from eq. (B.1).

    Parameters
    ----------
    ocp : CubicOCP
        The problem (arm, box on z, action).
    target : array_like
        Hand position, m.
    q_near : array_like
        (nq,) configuration the answer should be near (angles are unwrapped to it).

    Returns
    -------
    numpy.ndarray
        (nq,) configuration, clipped to the joint bounds.

    """
    par = ocp.arm.params
    l1, l2 = float(par.L1), float(par.L2)
    target = np.asarray(target, dtype=float)
    q_near = np.asarray(q_near, dtype=float)
    dist = float(np.linalg.norm(target))
    direction = target / dist if dist > 1e-9 else -np.eye(ocp.nc)[-1]
    dist = min(max(dist, abs(l1 - l2) + 1e-3), (l1 + l2) * (1.0 - 1e-4))
    cos_e = np.clip((dist ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2), -1.0, 1.0)
    the = float(np.arccos(cos_e))
    if ocp.nq == 2:
        th1 = np.arctan2(-direction[1], -direction[0]) - np.arctan2(
            l2 * np.sin(the), l1 + l2 * np.cos(the))
        q = np.array([th1, the])
    else:
        hand = dist * direction
        along = (l1 ** 2 - l2 ** 2 + dist ** 2) / (2.0 * dist)
        radius = np.sqrt(max(l1 ** 2 - along ** 2, 0.0))
        down = np.array([0.0, 0.0, -1.0]) + direction[2] * direction
        if np.linalg.norm(down) < 1e-9:
            down = np.array([1.0, 0.0, 0.0]) - direction[0] * direction
        down = down / np.linalg.norm(down)
        elbow = along * direction + radius * down
        n_u = elbow / np.linalg.norm(elbow)
        n_f = (hand - elbow) / np.linalg.norm(hand - elbow)
        axis = np.cross(n_u, n_f)
        if np.linalg.norm(axis) < 1e-9:
            axis = np.cross(n_u, [1.0, 0.0, 0.0])
        axis = axis / np.linalg.norm(axis)
        rot = np.stack([np.cross(-n_u, axis), -n_u, axis], axis=1)
        thy = np.arcsin(np.clip(-rot[2, 0], -1.0, 1.0))
        thz = np.arctan2(rot[1, 0], rot[0, 0])
        thx = np.arctan2(rot[2, 1], rot[2, 2])
        branches = [np.array([thz, thy, thx, the]),
                    np.array([thz + np.pi, np.pi - thy, thx + np.pi, the])]
        best = None
        for cand in branches:
            cand = cand.copy()
            cand[:3] = q_near[:3] + np.mod(cand[:3] - q_near[:3] + np.pi, 2 * np.pi) - np.pi
            dist_q = np.linalg.norm(cand - q_near)
            if best is None or dist_q < best[0]:
                best = (dist_q, cand)
        q = best[1]
    q[:-1] = q_near[:-1] + np.mod(q[:-1] - q_near[:-1] + np.pi, 2 * np.pi) - np.pi
    return np.clip(q, ocp.z_lower[:ocp.nq], ocp.z_upper[:ocp.nq])


def initial_guesses(ocp, x0, target):
    """
    Return the starting decision vectors of the multi-start solve.

    Final postures a fraction (1, 0.6, 0.25) of the way to an inverse-kinematics
    posture at the target, at rest, with durations 0.8 s and 0.5 s; for punching also
    final postures at the target with forward hand velocities of 1.5 and 5 m/s, and
    swings: the arm hanging at the end with the fastest forward hand velocity the
    velocity bound allows, in 0.3 s and in 0.8 s (the cubic then swings the arm back
    first: a countermovement).

    Parameters
    ----------
    ocp : CubicOCP
        The problem (arm, box on z, action).
    x0 : array_like
        (2 nq,) start state.
    target : array_like
        Target c.

    Returns
    -------
    numpy.ndarray
        (n, nz) decision vectors.

    """
    x0 = np.asarray(x0, dtype=float)
    q0 = x0[:ocp.nq]
    q_goal = inverse_kinematics(ocp, target, q0)
    zeros = np.zeros(ocp.nq)
    guesses = []
    for frac, tf in ((1.0, DEFAULT_TF_GUESS), (0.6, DEFAULT_TF_GUESS), (1.0, 0.5),
                     (0.25, DEFAULT_TF_GUESS)):
        guesses.append(np.concatenate([q0 + frac * (q_goal - q0), zeros, [np.log(tf)]]))
    guesses = [ocp.clip(g) for g in guesses]
    if ocp.action == 'punch':
        _, jac = ocp._f_fk_jac(q_goal)
        jac = np.asarray(jac)
        for speed in (1.5, 5.0):
            v = np.zeros(ocp.nc)
            v[0] = speed
            qd_f = np.linalg.lstsq(jac, v, rcond=None)[0]
            guesses.append(ocp.clip(np.concatenate([q_goal, qd_f,
                                                    [np.log(DEFAULT_TF_GUESS)]])))
        reach = float(ocp.arm.params.L1 + ocp.arm.params.L2)
        below = np.zeros(ocp.nc)
        below[-1] = -0.98 * reach
        q_hang = inverse_kinematics(ocp, below, q0)
        _, jac = ocp._f_fk_jac(q_hang)
        v = np.zeros(ocp.nc)
        v[0] = 1.0
        qd_dir = np.linalg.lstsq(np.asarray(jac), v, rcond=None)[0]
        qd_f = 0.95 * ocp.qd_bound * qd_dir / max(np.max(np.abs(qd_dir)), 1e-9)
        for tf in (0.3, DEFAULT_TF_GUESS):
            guesses.append(ocp.clip(np.concatenate([q_hang, qd_f, [np.log(tf)]])))
    return np.array(guesses)


def random_starts(ocp, n, rng):
    """
    Random decision vectors (the thesis's random initialisations, sec. 2.1.1).

    Parameters
    ----------
    ocp : CubicOCP
        The problem (arm, box on z, action).
    n : int
        Number of vectors.
    rng : numpy.random.Generator
        Source of randomness.

    Returns
    -------
    numpy.ndarray
        (n, nz): final angles uniform within the joint bounds (within +-pi where a
        bound is infinite), final velocities N(0, 1) rad/s clipped to the bound, tf
        log-uniform in [0.3, 1.5] s.

    """
    lo = np.where(np.isfinite(ocp.z_lower[:ocp.nq]), ocp.z_lower[:ocp.nq], -np.pi)
    hi = np.where(np.isfinite(ocp.z_upper[:ocp.nq]), ocp.z_upper[:ocp.nq], np.pi)
    q_f = rng.uniform(lo, hi, size=(n, ocp.nq))
    qd_f = rng.standard_normal((n, ocp.nq))
    tau = rng.uniform(np.log(0.3), np.log(1.5), size=(n, 1))
    return ocp.clip(np.concatenate([q_f, qd_f, tau], axis=1))
