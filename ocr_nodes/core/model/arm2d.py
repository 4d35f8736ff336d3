"""
Planar two-link arm in the sagittal x-z plane (thesis sec. 2.3.1, appendix B).

q = (th1, th2): th1 is the angle of the upper arm with the horizontal, th2 the relative
elbow angle (so th1 + th2 is the angle of the lower arm with the horizontal, Table B.1).
Coordinates are (x, z) of the base frame of the 3D arm restricted to its sagittal plane,
origin at the shoulder, gravity along -z. The hand is at eq. (B.1)

    e = (-L1 cos th1 - L2 cos(th1 + th2),  -L1 sin th1 - L2 sin(th1 + th2)),

and its x velocity is eq. (B.2). The dynamics M(q) qdd + C(q, qd) qd + N(q) = u are
eqs. (B.3)-(B.6); they are derived here symbolically by the Lagrangian route (link CoM
positions, M = sum m_i Jv_i^T Jv_i + I_i Jw_i^T Jw_i, V = g (m1 z1 + m2 z2)) and checked in
the tests against the closed forms (B.4)-(B.6) and against pinocchio. The scalar moments
I_1, I_2 are the transverse moments of the cylinders about their CoM (``I[0][0]``).
"""
import casadi as ca
import numpy as np

from ocr_nodes.core.model.base import ArmModel
from ocr_nodes.core.model.lagrangian import lagrangian_bias, mass_matrix


def lift_to_3d(points):
    """
    Put points of the planar arm's plane into the 3D base frame: (x, z) -> (x, 0, z).

    The planar arm moves in the sagittal x-z plane of the 3D arm's base frame (x forward,
    z up, origin at the shoulder), so its points have y = 0 there.

    Parameters
    ----------
    points : array_like, shape (..., 2) or (..., 3)
        Planar points (x, z); 3D points are returned unchanged.

    Returns
    -------
    numpy.ndarray, shape (..., 3)

    """
    p = np.asarray(points, dtype=float)
    if p.shape[-1] == 3:
        return p
    return np.stack([p[..., 0], np.zeros(p.shape[:-1]), p[..., 1]], axis=-1)


class Arm2D(ArmModel):
    """
    Two-degree-of-freedom planar arm, appendix B.

    Parameters
    ----------
    params : ArmParams
        Link lengths, CoM locations, masses; the transverse inertia entries are used.

    Attributes
    ----------
    nq : int
        Number of joints (2); the state has ``2 * nq`` entries.
    f_fk, f_jac, f_hand_vel, f_mass, f_gravity, f_bias, f_id, f_fd, f_xdot : casadi.Function
        ``fk(q) -> e = (x, z)`` eq. (B.1); ``jac(q) -> (2, 2)``; ``hand_vel(q, qd) -> (2)``
        (its x entry is eq. (B.2)); ``mass(q)`` eq. (B.4); ``gravity(q)`` eq. (B.6);
        ``bias(q, qd) -> C qd + N`` eqs. (B.5)-(B.6); ``id(q, qd, qdd) -> u`` eq. (B.3);
        ``fd(q, qd, u) -> qdd``; ``xdot(x, u) -> (qd, qdd)``.

    """

    nq = 2

    def __init__(self, params):
        self.inertia1 = float(params.I1[0][0])
        self.inertia2 = float(params.I2[0][0])
        super().__init__(params)

    def _positions_sx(self, q):
        p = self.params
        c1, s1 = ca.cos(q[0]), ca.sin(q[0])
        c12, s12 = ca.cos(q[0] + q[1]), ca.sin(q[0] + q[1])
        elbow = ca.vertcat(-p.L1 * c1, -p.L1 * s1)
        return {
            'com1': ca.vertcat(-p.l1 * c1, -p.l1 * s1),
            'com2': elbow + ca.vertcat(-p.l2 * c12, -p.l2 * s12),
            'hand': elbow + ca.vertcat(-p.L2 * c12, -p.L2 * s12),
        }

    def _lagrangian_sx(self, q, qd):
        p = self.params
        pos = self._positions_sx(q)
        links = [(p.m1, pos['com1'], ca.DM([[1.0, 0.0]]), [[self.inertia1]]),
                 (p.m2, pos['com2'], ca.DM([[1.0, 1.0]]), [[self.inertia2]])]
        mass = mass_matrix(q, links)
        potential = p.g * (p.m1 * pos['com1'][1] + p.m2 * pos['com2'][1])
        coriolis, gravity = lagrangian_bias(q, qd, mass, potential)
        return mass, coriolis, gravity

    def _hand_sx(self, q):
        """Hand position of eq. (B.1) in SX."""
        return self._positions_sx(q)['hand']

    def _inverse_dynamics_sx(self, q, qd, qdd, gravity_on):
        """Torques of eq. (B.3) from the Lagrangian route, in SX."""
        mass, coriolis, gravity = self._lagrangian_sx(q, qd)
        return ca.mtimes(mass, qdd) + coriolis + gravity_on * gravity

    # ------------------------------------------------------------------ numpy kinematics
    def _point(self, q, dist):
        q = np.asarray(q, dtype=float)
        th1, th12 = q[..., 0], q[..., 0] + q[..., 1]
        x = -self.params.L1 * np.cos(th1) - dist * np.cos(th12)
        z = -self.params.L1 * np.sin(th1) - dist * np.sin(th12)
        return np.stack([x, z], axis=-1)

    def fk(self, q):
        """
        Hand position (x, z), eq. (B.1).

        Parameters
        ----------
        q : array_like, shape (..., 2)
            Joint angles (th1, th2) in rad.

        Returns
        -------
        numpy.ndarray, shape (..., 2)
            Hand position in m.

        """
        return self._point(q, self.params.L2)

    def elbow(self, q):
        """Elbow position (..., 2) for q (..., 2)."""
        return self._point(q, 0.0)

    def wrist(self, q):
        """Wrist position (..., 2), at L1 + 0.146 H along the arm, for q (..., 2)."""
        return self._point(q, self.params.forearm_length)

    def com_positions(self, q):
        """Link CoM positions (..., 2, 2): upper arm, lower arm, each (x, z)."""
        q = np.asarray(q, dtype=float)
        th1 = q[..., 0]
        com1 = -self.params.l1 * np.stack([np.cos(th1), np.sin(th1)], axis=-1)
        return np.stack([com1, self._point(q, self.params.l2)], axis=-2)

    def jacobian(self, q):
        """
        Hand-position Jacobian de/dq (..., 2, 2) of eq. (B.1), closed form.

        Parameters
        ----------
        q : array_like, shape (..., 2)
            Joint angles.

        Returns
        -------
        numpy.ndarray, shape (..., 2, 2)
            Rows (x, z), columns (th1, th2).

        """
        q = np.asarray(q, dtype=float)
        p = self.params
        th1, th12 = q[..., 0], q[..., 0] + q[..., 1]
        s1, c1, s12, c12 = np.sin(th1), np.cos(th1), np.sin(th12), np.cos(th12)
        row_x = np.stack([p.L1 * s1 + p.L2 * s12, p.L2 * s12], axis=-1)
        row_z = np.stack([-p.L1 * c1 - p.L2 * c12, -p.L2 * c12], axis=-1)
        return np.stack([row_x, row_z], axis=-2)
