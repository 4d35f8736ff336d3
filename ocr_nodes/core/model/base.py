"""
What the two arm models have in common: the CasADi functions of their dynamics.

An arm model (:class:`~ocr_nodes.core.model.arm3d.Arm3D`, appendix A;
:class:`~ocr_nodes.core.model.arm2d.Arm2D`, appendix B) says where its hand is
(``_hand_sx``, eq. (A.5) / (B.1)) and what torques move it (``_inverse_dynamics_sx``,
eq. (A.17) / (B.3)); from those two the base builds, once per arm, the SX functions the
solvers use (:func:`~ocr_nodes.core.model.lagrangian.make_functions`: forward kinematics,
Jacobian, hand velocity, mass matrix, gravity, bias, inverse and forward dynamics,
x_dot of eq. (2.2)), their cached maps over many time nodes, and the numpy hand velocity
from the subclass's closed-form Jacobian.
"""
import casadi as ca
import numpy as np
from ocr_nodes.core.model.lagrangian import make_functions

#: the functions every arm provides, ``f_<name>`` (see the subclasses' docstrings)
FUNCTIONS = ('fk', 'jac', 'hand_vel', 'mass', 'gravity', 'bias', 'id', 'fd', 'xdot')


class ArmModel:
    """
    Base of the arm models: built from anthropometric parameters, picklable by them.

    Parameters
    ----------
    params : ArmParams
        Link lengths, CoM locations, masses and inertia tensors
        (:func:`ocr_nodes.core.model.anthropometrics.arm_params`).

    """

    #: number of joints; the state has ``2 * nq`` entries
    nq = 0

    def __init__(self, params):
        self.params = params
        self._maps = {}
        q = ca.SX.sym('q', self.nq)
        qd = ca.SX.sym('qd', self.nq)
        funcs = make_functions(q, qd, self._inverse_dynamics_sx, self._hand_sx(q))
        for name in FUNCTIONS:
            setattr(self, 'f_' + name, funcs[name])

    def __reduce__(self):
        return (type(self), (self.params,))

    def _hand_sx(self, q):
        """Hand position e(q) in SX (subclasses)."""
        raise NotImplementedError

    def _inverse_dynamics_sx(self, q, qd, qdd, gravity_on):
        """Joint torques u(q, qd, qdd), gravity scaled by ``gravity_on``, in SX (subclasses)."""
        raise NotImplementedError

    def jacobian(self, q):
        """Hand-position Jacobian de/dq (..., nc, nq) in closed form (subclasses)."""
        raise NotImplementedError

    def f_id_map(self, n):
        """
        Return ``f_id`` mapped over ``n`` columns (cached).

        Parameters
        ----------
        n : int
            Number of time nodes.

        Returns
        -------
        casadi.Function
            ``(q (nq, n), qd (nq, n), qdd (nq, n)) -> u (nq, n)``.

        """
        return self._mapped('id', n)

    def f_fd_map(self, n):
        """Return ``f_fd`` mapped over ``n`` columns (cached): (q, qd, u) (nq, n) -> qdd."""
        return self._mapped('fd', n)

    def _mapped(self, name, n):
        key = (name, int(n))
        if key not in self._maps:
            self._maps[key] = getattr(self, 'f_' + name).map(int(n))
        return self._maps[key]

    def hand_velocity(self, q, qd):
        """Return the hand velocity e_dot = J(q) qd (m/s): :meth:`hand_and_velocity`'s second."""
        return self.hand_and_velocity(q, qd)[1]

    def hand_and_velocity(self, q, qd):
        """
        Hand position and velocity e_dot = J(q) qd (here ``fk(q)`` and ``jacobian(q) @ qd``).

        Parameters
        ----------
        q, qd : array_like, shape (..., nq)
            Joint angles (rad) and velocities (rad/s).

        Returns
        -------
        tuple of numpy.ndarray, shape (..., nc) each
            Hand position (m) and velocity (m/s; for the planar arm the x entry is eq. (B.2)).

        """
        qd = np.asarray(qd, dtype=float)
        return self.fk(q), np.einsum('...ij,...j->...i', self.jacobian(q), qd)
