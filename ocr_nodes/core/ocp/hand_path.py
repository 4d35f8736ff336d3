"""
Plans whose hand moves on a cubic: the hand-space family of the cubic transcription.

In the joint-space family of sec. 2.1.1 (:func:`ocr_nodes.core.ocp.cubic._cubic_sym`) a
plan is fixed by its end state and duration, and between them the joints trace cubics: from
the hanging arm to a raised, bent one the hand moves on an arc. The weights choose the end
posture and the speed, never the path. People's hand paths are nearly straight (Flash &
Hogan 1985; thesis sec. 3.3.2). This family keeps the decision vector z = (q_f, qd_f,
log tf), the costs (2.3)/(2.7) and the torques by inverse dynamics, and changes only what
happens between the two states: the hand position p (3) and the elbow's swivel angle psi
about the shoulder-hand axis are the cubics (endpoint form, as the joints are there), and
the joint angles follow from the closed-form inverse kinematics of appendix A. From rest to
rest the hand moves on a straight line.

The swivel is measured in a frame carried along with the shoulder-hand axis n: the start
posture's elbow direction (perpendicular to n_0) turned by the smallest rotation that takes
n_0 to n. That frame is smooth everywhere but at n = -n_0 (a reach to the opposite
direction), unlike a swivel measured from a fixed direction, which is singular wherever n
meets it, and psi(0) = 0. The rotation has the factor 1 / (1 + n_0 . n) (5 for a target
143 degrees from the rest direction); carrying the frame in two halves, through the middle
direction, keeps it below 0.76 there but did not speed up such reaches: their straight line
passes near the shoulder, at the elbow's flexion bound (README, hand plans).

Inverse kinematics (the forms of :mod:`ocr_nodes.core.tracking.ik`): the elbow angle from
|p| (law of cosines; |p| held inside the reachable shell), the elbow on its circle at the
swivel angle, R1 = [R1 e_x, -n_u, R1 e_x x -n_u] and its z-y-x Euler angles; of the two
Euler sets, and of the 2 pi shifts, the one nearest the straight joint-space interpolation
q_0 + s (q_f - q_0) is taken, so that q(0) = q_0 and q(1) = q_f exactly. Velocities and
accelerations are the derivatives of q(s) in s (symbolic).
"""
import casadi as ca
import numpy as np

#: the elbow angle stays at least this far from straight (rad): there the forearm plane, and
#: with it the upper arm's roll, is undetermined
MIN_ELBOW_RAD = 0.02


def _unit(v):
    return v / ca.norm_2(v)


def _carry(n0, n, v):
    """Apply to v the smallest rotation that takes unit n0 to unit n (Rodrigues)."""
    c = ca.cross(n0, n)
    k = 1.0 / (1.0 + ca.dot(n0, n))
    return v + ca.cross(c, v) + k * ca.cross(c, ca.cross(c, v))


def _near(angle, ref):
    """``angle`` shifted by a multiple of 2 pi to lie within pi of ``ref`` (smooth)."""
    return ref + ca.atan2(ca.sin(angle - ref), ca.cos(angle - ref))


class HandPath:
    """
    The hand-space cubic family of one 3D arm (appendix A), as SX expressions.

    Parameters
    ----------
    arm : Arm3D
        The arm (its segment lengths and kinematics).

    """

    #: the family's name (``CubicOCP(path=...)``)
    name = 'hand'

    def __init__(self, arm):
        if int(arm.nq) != 4:
            raise ValueError('the hand-space plan family is for the 3D arm (4 joints), '
                             'got %d joints' % arm.nq)
        self.arm = arm
        self.nq = 4
        self.l1 = float(arm.params.L1)
        self.l2 = float(arm.params.L2)
        #: (t, x0, z) -> q, qd, qdd at normalised time t
        self.function = self._build()
        self._mapped = {}
        self._call = None

    def _points(self, q):
        kin = self.arm._kinematics_sx(q)
        return kin['elbow'], kin['hand']

    def _swivel(self, elbow, hand, n0, u0):
        """Swivel angle of the elbow about the shoulder-hand axis, from the carried u0."""
        n = _unit(hand)
        u = _carry(n0, n, u0)
        w = ca.cross(n, u)
        return ca.atan2(ca.dot(elbow, w), ca.dot(elbow, u))

    def _task_state(self, q, qd, n0, u0):
        """(p, psi) and their time derivatives for a joint state (n0, u0 held fixed)."""
        qs = ca.SX.sym('q', self.nq)
        elbow, hand = self._points(qs)
        y = ca.vertcat(hand, self._swivel(elbow, hand, n0, u0))
        y_q, jac_q = ca.substitute([y, ca.jacobian(y, qs)], [qs], [q])
        return y_q, ca.mtimes(jac_q, qd)

    def _ik(self, y, n0, u0, q_ref):
        """Joint angles of task point y = (p, psi), on the branch nearest q_ref."""
        l1, l2 = self.l1, self.l2
        hand = y[:3]
        dist = ca.norm_2(hand)
        n = hand / dist
        d_hi = ca.sqrt(l1 ** 2 + l2 ** 2 + 2.0 * l1 * l2 * ca.cos(MIN_ELBOW_RAD))
        d = ca.fmin(ca.fmax(dist, abs(l1 - l2) + 1e-3), d_hi)
        cos_e = (d ** 2 - l1 ** 2 - l2 ** 2) / (2.0 * l1 * l2)
        sin_e = ca.sqrt(1.0 - cos_e ** 2)
        along = (l1 ** 2 + d ** 2 - l2 ** 2) / (2.0 * d)
        radius = ca.sqrt(l1 ** 2 - along ** 2)
        u = _carry(n0, n, u0)
        w = ca.cross(n, u)
        elbow = along * n + radius * (ca.cos(y[3]) * u + ca.sin(y[3]) * w)
        n_u = elbow / l1
        n_f = (d * n - elbow) / l2
        rx = (n_f - cos_e * n_u) / sin_e
        ry = -n_u
        rz = ca.cross(rx, ry)
        # z-y-x Euler angles of R1 = [rx, ry, rz] (columns), both sets
        b = ca.atan2(-rx[2], ca.sqrt(rx[0] ** 2 + rx[1] ** 2))
        a = ca.atan2(rx[1], rx[0])
        c = ca.atan2(ry[2], rz[2])
        the = ca.atan2(sin_e, cos_e)
        sets = []
        for aa, bb, cc in ((a, b, c), (a + ca.pi, ca.pi - b, c + ca.pi)):
            sets.append(ca.vertcat(_near(aa, q_ref[0]), _near(bb, q_ref[1]),
                                   _near(cc, q_ref[2]), the))
        dist_a = ca.sumsqr(sets[0][:3] - q_ref[:3])
        dist_b = ca.sumsqr(sets[1][:3] - q_ref[:3])
        return ca.if_else(dist_a <= dist_b, sets[0], sets[1])

    def _build(self):
        """q(t), dq/dt, d2q/dt2 of normalised time t for (x0, z), as one SX function."""
        nq = self.nq
        x0 = ca.SX.sym('x0', 2 * nq)
        z = ca.SX.sym('z', 2 * nq + 1)
        t = ca.SX.sym('t')
        tf = ca.exp(z[2 * nq])
        q0, qd0 = x0[:nq], x0[nq:2 * nq]
        qf, qdf = z[:nq], z[nq:2 * nq]
        e0, p0 = self._points(q0)
        n0 = _unit(p0)
        u0 = _unit(e0 - ca.dot(e0, n0) * n0)
        y0, yd0 = self._task_state(q0, qd0, n0, u0)
        y1, yd1 = self._task_state(qf, qdf, n0, u0)
        v0, v1 = yd0 * tf, yd1 * tf
        dy = y1 - y0
        b2 = 3.0 * dy - 2.0 * v0 - v1
        b3 = -2.0 * dy + v0 + v1
        y = y0 + t * (v0 + t * (b2 + t * b3))
        q = self._ik(y, n0, u0, q0 + t * (qf - q0))
        dq = ca.jacobian(q, t)
        ddq = ca.jacobian(dq, t)
        return ca.Function('ocr_hand_path', [t, x0, z], [q, dq / tf, ddq / tf ** 2])

    def states(self, x0, z, s):
        """
        q, qd, qdd and tf of a plan at normalised time s, as SX (the ``_cubic_sym`` form).

        Parameters
        ----------
        x0 : casadi.SX
            (8,) start state (q0, qd0).
        z : casadi.SX
            (9,) decision vector (q_f, qd_f, log tf).
        s : casadi.SX or float
            Normalised time t / tf.

        Returns
        -------
        tuple
            q, qd, qdd (4,) and tf.

        """
        q, qd, qdd = self.function(s, x0, z)
        return q, qd, qdd, ca.exp(z[2 * self.nq])

    def build_compiled(self):
        """
        Evaluate :meth:`evaluate` in generated C from now on (cached on disk; ~2 s to build).

        Returns
        -------
        bool
            Whether the compiled evaluation is in use (False without a C compiler).

        """
        from ocr_nodes.core.codegen import buffered, compile_fast
        nq, w = self.nq, self.WIDTH
        cols = ca.MX.sym('col', 1 + 4 * nq + 1, w)
        t, x0, z = cols[0, :], cols[1:1 + 2 * nq, :], cols[1 + 2 * nq:, :]
        out = self.function.map(w, 'serial')(t, x0, z)
        wrapped = ca.Function('ocr_hand_path_%d_x%d' % (nq, w), [cols], [ca.vertcat(*out)])
        compiled = compile_fast(wrapped)
        self._call = buffered(compiled) if compiled is not None else None
        return self._call is not None

    #: plans per call of the compiled evaluation (and most per call of the VM's)
    WIDTH = 256

    def _evaluate_block(self, rows):
        """(q, qd, qdd) rows (m, 3 nq) of at most WIDTH packed rows (t, x0, z)."""
        m = rows.shape[0]
        if self._call is None:   # the VM's map of m plans, one per size (at most WIDTH)
            mapped = self._mapped.get(m)
            if mapped is None:
                mapped = self._mapped[m] = self.function.map(m, 'serial')
            nq = self.nq
            return np.vstack([np.asarray(o) for o in mapped(rows[:, 0][None, :],
                                                            rows[:, 1:1 + 2 * nq].T,
                                                            rows[:, 1 + 2 * nq:].T)]).T
        ins, outs, trigger = self._call.arrays()
        cols = ins[0].reshape(self.WIDTH, rows.shape[1])
        cols[:m] = rows
        cols[m:] = rows[-1]
        trigger()
        return outs[0].reshape(self.WIDTH, -1)[:m]

    def evaluate(self, x0, z, s):
        """
        q, qd, qdd of plans at normalised times (numpy).

        Generated C in calls of ``WIDTH`` plans after :meth:`build_compiled`, else CasADi's virtual
        machine on the mapped function.

        Parameters
        ----------
        x0 : numpy.ndarray
            (..., 8) start states.
        z : numpy.ndarray
            (..., 9) decision vectors.
        s : numpy.ndarray
            (...) normalised times.

        Returns
        -------
        tuple of numpy.ndarray
            q, qd, qdd, each (..., 4).

        """
        nq = self.nq
        shape = np.broadcast_shapes(np.shape(x0)[:-1], np.shape(z)[:-1], np.shape(s))
        n = int(np.prod(shape))
        if n == 0:
            return tuple(np.zeros(shape + (nq,)) for _ in range(3))
        rows = np.empty((n, 1 + 4 * nq + 1))
        rows[:, 0] = np.broadcast_to(s, shape).reshape(n)
        rows[:, 1:1 + 2 * nq] = np.broadcast_to(x0, shape + (2 * nq,)).reshape(n, 2 * nq)
        rows[:, 1 + 2 * nq:] = np.broadcast_to(z, shape + (2 * nq + 1,)).reshape(n, -1)
        out = np.empty((n, 3 * nq))
        for a in range(0, n, self.WIDTH):
            b = min(n, a + self.WIDTH)
            out[a:b] = self._evaluate_block(rows[a:b])
        return tuple(out[:, k * nq:(k + 1) * nq].reshape(shape + (nq,)) for k in range(3))
