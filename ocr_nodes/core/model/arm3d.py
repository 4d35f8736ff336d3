"""
Three-dimensional two-link arm of the thesis (sec. 2.2.1, appendix A).

Base frame at the shoulder: x forward, y left, z up; the reference pose (all angles zero,
Fig. 2.1) is the arm held straight along -y; the arm hanging at the side is thx = pi/2.
Configuration q = (thz, thy, thx, the), eq. (A.1); state x = (q, qd), eq. (A.2).

Kinematics, eq. (A.4): with the twists of eq. (A.3),

    e = exp(xi_z thz) exp(xi_y thy) exp(xi_x thx) exp(xi_e the) [0, -(L1 + L2), 0],

i.e. the shoulder rotations R1 = Rz(thz) Ry(thy) Rx(thx) about the base axes at the shoulder
and the elbow rotation Rz(the) about the z axis through (0, -L1, 0) in the reference pose.
The closed form is eq. (A.5); the heights of the centres of mass are eq. (A.13).

Dynamics, eq. (A.17) M(q) qdd + C(q, qd) qd + N(q) = u, gravity along -z. The solver
Functions are built once per arm in CasADi SX from a symbolic recursive Newton-Euler pass
(about 200 SX instructions for u(q, qd, qdd); M(q) from its columns, forward dynamics by a
symbolic Cholesky solve). :meth:`Arm3D.lagrangian_functions` derives the same M, C qd and N
independently by the thesis's Lagrangian route (link Jacobians, M = sum J^T M_i J of
eq. (A.11), V = g (m1 h1 + m2 h2) of eq. (A.14), C qd = Mdot qd - 1/2 d/dq(qd^T M qd),
N = dV/dq); the tests check both against each other, against eq. (A.18) and against
pinocchio. Use ``f_id_map(n)`` to evaluate many time nodes in one call.
"""
import casadi as ca
import numpy as np

from ocr_nodes.core.model.base import ArmModel
from ocr_nodes.core.model.lagrangian import lagrangian_bias, mass_matrix


def _rx(c, s, v):
    return (v[0], c * v[1] - s * v[2], s * v[1] + c * v[2])


def _ry(c, s, v):
    return (c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2])


def _rz(c, s, v):
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


def _rot_x_sx(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0), ca.horzcat(0, c, -s), ca.horzcat(0, s, c))


def _rot_y_sx(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s), ca.horzcat(0, 1, 0), ca.horzcat(-s, 0, c))


def _rot_z_sx(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))


class Arm3D(ArmModel):
    """
    Four-degree-of-freedom arm (3 shoulder rotations, 1 elbow rotation), appendix A.

    Parameters
    ----------
    params : ArmParams
        Link lengths, CoM locations, masses and inertia tensors
        (:func:`ocr_nodes.core.model.anthropometrics.arm_params`).

    Attributes
    ----------
    nq : int
        Number of joints (4); the state has ``2 * nq`` entries.
    f_fk, f_jac, f_hand_vel, f_mass, f_gravity, f_bias, f_id, f_fd, f_xdot : casadi.Function
        ``fk(q) -> e (3)`` eq. (A.5); ``jac(q) -> (3, 4)``; ``hand_vel(q, qd) -> (3)``;
        ``mass(q) -> M (4, 4)`` eq. (A.11); ``gravity(q) -> N (4)`` eq. (A.18);
        ``bias(q, qd) -> C(q, qd) qd + N(q)``; ``id(q, qd, qdd) -> u`` eq. (A.17);
        ``fd(q, qd, u) -> qdd``; ``xdot(x, u) -> (qd, qdd)``, the f of eqs. (2.2)/(3.7).
        SX inside; callable with numpy, SX or MX arguments.

    """

    nq = 4

    # ------------------------------------------------------------------ symbolic model
    def _kinematics_sx(self, q):
        """Rotations, elbow, CoM and hand positions of eq. (A.4) in SX."""
        p = self.params
        rz, ry, rx = _rot_z_sx(q[0]), _rot_y_sx(q[1]), _rot_x_sx(q[2])
        rot1 = ca.mtimes([rz, ry, rx])
        rot2 = ca.mtimes(rot1, _rot_z_sx(q[3]))
        elbow = ca.mtimes(rot1, ca.DM([0.0, -p.L1, 0.0]))
        return {
            'rz': rz, 'ry': ry, 'rot1': rot1, 'rot2': rot2, 'elbow': elbow,
            'com1': ca.mtimes(rot1, ca.DM([0.0, -p.l1, 0.0])),
            'com2': elbow + ca.mtimes(rot2, ca.DM([0.0, -p.l2, 0.0])),
            'hand': elbow + ca.mtimes(rot2, ca.DM([0.0, -p.L2, 0.0])),
        }

    def _hand_sx(self, q):
        """Hand position of eq. (A.4) in SX."""
        return self._kinematics_sx(q)['hand']

    def _inverse_dynamics_sx(self, q, qd, qdd, gravity_on):
        """
        Joint torques of eq. (A.17) by the recursive Newton-Euler algorithm, in SX.

        Frames: joint 0 (z), 1 (y), 2 (x) at the shoulder, 3 (z) at the elbow; link 1 is
        attached to frame 2, link 2 to frame 3. Gravity enters as an upward base
        acceleration g z. Same quantities as the Lagrangian form (A.11)-(A.17), about ten
        times fewer SX instructions.
        """
        p = self.params
        axis = [ca.DM([0.0, 0.0, 1.0]), ca.DM([0.0, 1.0, 0.0]), ca.DM([1.0, 0.0, 0.0]),
                ca.DM([0.0, 0.0, 1.0])]
        rot = [_rot_z_sx(q[0]), _rot_y_sx(q[1]), _rot_x_sx(q[2]), _rot_z_sx(q[3])]
        to_elbow = ca.DM([0.0, -p.L1, 0.0])
        omega = ca.SX.zeros(3, 1)
        alpha = ca.SX.zeros(3, 1)
        acc = ca.vertcat(0.0, 0.0, gravity_on * p.g)
        kin = []
        for i in range(4):
            if i == 3:  # move the origin from the shoulder to the elbow
                centripetal = ca.cross(omega, ca.cross(omega, to_elbow))
                acc = acc + ca.cross(alpha, to_elbow) + centripetal
            omega_in = ca.mtimes(rot[i].T, omega)
            omega = omega_in + qd[i] * axis[i]
            alpha = (ca.mtimes(rot[i].T, alpha) + ca.cross(omega_in, qd[i] * axis[i])
                     + qdd[i] * axis[i])
            acc = ca.mtimes(rot[i].T, acc)
            kin.append((omega, alpha, acc))

        def link_wrench(mass, inertia, com, omega, alpha, acc):
            acc_com = acc + ca.cross(alpha, com) + ca.cross(omega, ca.cross(omega, com))
            force = mass * acc_com
            inertia = ca.DM(inertia)
            moment = ca.mtimes(inertia, alpha) + ca.cross(omega, ca.mtimes(inertia, omega))
            return force, moment + ca.cross(com, force)

        force2, moment2 = link_wrench(p.m2, np.array(p.I2), ca.DM([0.0, -p.l2, 0.0]), *kin[3])
        force1, moment1 = link_wrench(p.m1, np.array(p.I1), ca.DM([0.0, -p.l1, 0.0]), *kin[2])
        force2_in_1 = ca.mtimes(rot[3], force2)
        moment_x = moment1 + ca.mtimes(rot[3], moment2) + ca.cross(to_elbow, force2_in_1)
        moment_y = ca.mtimes(rot[2], moment_x)
        moment_z = ca.mtimes(rot[1], moment_y)
        return ca.vertcat(moment_z[2], moment_y[1], moment_x[0], moment2[2])

    def lagrangian_functions(self):
        """
        Build M(q), C(q, qd) qd and N(q) by the Lagrangian route of eqs. (A.11)-(A.17).

        An independent derivation of the same dynamics (link Jacobians, eq. (A.11);
        potential (A.14); Lagrange's equations (A.16)), used to cross-check the
        Newton-Euler Functions. Slower to evaluate; not used by the solvers.

        Returns
        -------
        tuple of casadi.Function
            ``mass(q) -> M``, ``coriolis(q, qd) -> C qd``, ``gravity(q) -> N``.

        """
        p = self.params
        q = ca.SX.sym('q', 4)
        qd = ca.SX.sym('qd', 4)
        kin = self._kinematics_sx(q)
        ez = ca.DM([0.0, 0.0, 1.0])
        # spatial joint axes in the current pose; body angular velocity = R_i^T * spatial
        axes = ca.horzcat(ez, ca.mtimes(kin['rz'], ca.DM([0.0, 1.0, 0.0])),
                          ca.mtimes(ca.mtimes(kin['rz'], kin['ry']), ca.DM([1.0, 0.0, 0.0])),
                          ca.mtimes(kin['rot1'], ez))
        jw1 = ca.mtimes(kin['rot1'].T, ca.horzcat(axes[:, :3], ca.SX.zeros(3, 1)))
        jw2 = ca.mtimes(kin['rot2'].T, axes)
        links = [(p.m1, kin['com1'], jw1, np.array(p.I1)),
                 (p.m2, kin['com2'], jw2, np.array(p.I2))]
        mass = mass_matrix(q, links)
        potential = p.g * (p.m1 * kin['com1'][2] + p.m2 * kin['com2'][2])
        coriolis, gravity = lagrangian_bias(q, qd, mass, potential)
        return (ca.Function('lagrange_mass', [q], [ca.cse(mass)]),
                ca.Function('lagrange_coriolis', [q, qd], [ca.cse(coriolis)]),
                ca.Function('lagrange_gravity', [q], [ca.cse(gravity)]))

    # ------------------------------------------------------------------ numpy kinematics
    @staticmethod
    def _shoulder(q, v):
        """Apply R1 = Rz(thz) Ry(thy) Rx(thx) to the vector v (tuple of arrays)."""
        v = _rx(np.cos(q[..., 2]), np.sin(q[..., 2]), v)
        v = _ry(np.cos(q[..., 1]), np.sin(q[..., 1]), v)
        return _rz(np.cos(q[..., 0]), np.sin(q[..., 0]), v)

    def _along_forearm(self, q, dist):
        """Point at ``dist`` from the elbow along the lower arm, base frame, tuple."""
        zero = np.zeros(q.shape[:-1])
        ce, se = np.cos(q[..., 3]), np.sin(q[..., 3])
        v = (dist * se, -self.params.L1 - dist * ce, zero)
        return self._shoulder(q, v)

    def fk(self, q):
        """
        Hand position, eq. (A.5).

        Parameters
        ----------
        q : array_like, shape (..., 4)
            Joint angles (thz, thy, thx, the) in rad.

        Returns
        -------
        numpy.ndarray, shape (..., 3)
            Hand position in the base (shoulder) frame, m.

        """
        q = np.asarray(q, dtype=float)
        return np.stack(self._along_forearm(q, self.params.L2), axis=-1)

    def hand_and_velocity(self, q, qd):
        """
        Hand position, eq. (A.5), and velocity e_dot = J(q) qd from the joints' rates.

        The shoulder turns the arm at omega = z qd_z + (Rz y) qd_y + (Rz Ry x) qd_x, the
        elbow the forearm about R1 z (the axes of :meth:`joint_axes`): e_dot = omega x e +
        R1 (L2 cos the, L2 sin the, 0) qd_e, the product :meth:`jacobian` @ qd without
        forming J (a fifth of its cost for a batch).

        Parameters
        ----------
        q, qd : array_like, shape (..., 4)
            Joint angles (rad) and velocities (rad/s).

        Returns
        -------
        tuple of numpy.ndarray, shape (..., 3) each
            Hand position (m) and velocity (m/s) in the base (shoulder) frame.

        """
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        L1, L2 = self.params.L1, self.params.L2
        cz, sz = np.cos(q[..., 0]), np.sin(q[..., 0])
        cy, sy = np.cos(q[..., 1]), np.sin(q[..., 1])
        cx, sx = np.cos(q[..., 2]), np.sin(q[..., 2])
        ce, se = np.cos(q[..., 3]), np.sin(q[..., 3])
        zero = np.zeros(q.shape[:-1])

        def shoulder(v):
            return _rz(cz, sz, _ry(cy, sy, _rx(cx, sx, v)))
        e = shoulder((L2 * se, -L1 - L2 * ce, zero))
        turn = shoulder((L2 * ce * qd[..., 3], L2 * se * qd[..., 3], zero))
        w = (-sz * qd[..., 1] + cz * cy * qd[..., 2], cz * qd[..., 1] + sz * cy * qd[..., 2],
             qd[..., 0] - sy * qd[..., 2])
        velocity = (w[1] * e[2] - w[2] * e[1] + turn[0], w[2] * e[0] - w[0] * e[2] + turn[1],
                    w[0] * e[1] - w[1] * e[0] + turn[2])
        return np.stack(e, axis=-1), np.stack(velocity, axis=-1)

    def elbow(self, q):
        """Elbow position (..., 3) for joint angles q (..., 4)."""
        q = np.asarray(q, dtype=float)
        return np.stack(self._along_forearm(q, 0.0), axis=-1)

    def wrist(self, q):
        """Wrist position (..., 3), at L1 + 0.146 H along the arm, for q (..., 4)."""
        q = np.asarray(q, dtype=float)
        return np.stack(self._along_forearm(q, self.params.forearm_length), axis=-1)

    def com_positions(self, q):
        """
        Centres of mass of the two links.

        Parameters
        ----------
        q : array_like, shape (..., 4)
            Joint angles.

        Returns
        -------
        numpy.ndarray, shape (..., 2, 3)
            Upper-arm and lower-arm CoM; their z components are h1, h2 of eq. (A.13).

        """
        q = np.asarray(q, dtype=float)
        zero = np.zeros(q.shape[:-1])
        com1 = np.stack(self._shoulder(q, (zero, zero - self.params.l1, zero)), axis=-1)
        com2 = np.stack(self._along_forearm(q, self.params.l2), axis=-1)
        return np.stack([com1, com2], axis=-2)

    def joint_axes(self, q):
        """
        Joint axes (unit vectors) in the base frame at configuration q.

        Parameters
        ----------
        q : array_like, shape (..., 4)
            Joint angles.

        Returns
        -------
        numpy.ndarray, shape (..., 4, 3)
            Axes of thz, thy, thx, the: z, Rz y, Rz Ry x, R1 z.

        """
        q = np.asarray(q, dtype=float)
        zero = np.zeros(q.shape[:-1])
        one = np.ones(q.shape[:-1])
        cz, sz = np.cos(q[..., 0]), np.sin(q[..., 0])
        cy, sy = np.cos(q[..., 1]), np.sin(q[..., 1])
        a_z = (zero, zero, one)
        a_y = (-sz, cz, zero)
        a_x = _rz(cz, sz, (cy, zero, -sy))
        a_e = self._shoulder(q, (zero, zero, one))
        return np.stack([np.stack(a, axis=-1) for a in (a_z, a_y, a_x, a_e)], axis=-2)

    def jacobian(self, q):
        """
        Hand-position Jacobian de/dq in closed form (numpy).

        Column j is ``a_j x (e - p_j)`` with a_j the j-th joint axis in the base frame and
        p_j a point on it (the shoulder for j < 3, the elbow for the elbow joint).

        Parameters
        ----------
        q : array_like, shape (..., 4)
            Joint angles.

        Returns
        -------
        numpy.ndarray, shape (..., 3, 4)
            Jacobian; ``hand_velocity = jacobian(q) @ qd``.

        """
        q = np.asarray(q, dtype=float)
        axes = self.joint_axes(q)
        hand = self.fk(q)
        arms = np.stack([hand, hand, hand, hand - self.elbow(q)], axis=-2)
        return np.swapaxes(np.cross(axes, arms), -1, -2)
