"""
Solutions of the forward problem (ch. 2).

:class:`ForwardSolution` is a solved (or failed) problem: grid trajectory, hand path, cost
terms, report; :class:`CubicFit` a motion of the cubic family by its parameters.
"""
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ForwardSolution:
    """
    An optimal (or failed) trajectory of the discretised problem (2.3).

    Attributes
    ----------
    t : numpy.ndarray
        (M,) grid times, s.
    q, qd, qdd, u : numpy.ndarray
        (M, nq) joint angles (rad), velocities (rad/s), accelerations (rad/s^2), torques (N m).
    hand : numpy.ndarray
        (M, 3) or (M, 2) hand positions e(q) (eq. (A.5) / (B.1)), m.
    tf : float
        Final time, s.
    cost : float
        Objective J of eq. (2.3) with h of eq. (2.7) or (2.8).
    cost_terms : dict
        Weighted terms {'position', 'velocity', 'energy'}; they add up to ``cost``.
    success : bool
        The solver met its first-order optimality tolerance (never True for an
        unconverged or non-finite result).
    message : str
        Solver status in words.
    solve_ms : float
        Wall-clock solve time, ms.
    z : numpy.ndarray
        Decision vector, usable as a warm start (cubic: (q_f, qd_f, log tf)).
    hand_velocity : numpy.ndarray
        (M, 3) or (M, 2) hand velocities, m/s.
    x0 : numpy.ndarray
        (2 nq,) start state.
    target : numpy.ndarray
        Target c, m.
    action : str
        'reach' or 'punch'.
    w_p, w_v : float
        Weights of eq. (2.7)/(2.8).
    iterations : int
        Solver iterations (of the best start).
    kkt_error : float
        Infinity norm of the projected gradient (cubic) or IPOPT's dual infeasibility.
    method : str
        'cubic' or 'trapezoidal'.
    starts : int
        Number of starts tried.

    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    u: np.ndarray
    hand: np.ndarray
    tf: float
    cost: float
    cost_terms: dict
    success: bool
    message: str
    solve_ms: float
    z: np.ndarray
    hand_velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    x0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    target: np.ndarray = field(default_factory=lambda: np.zeros(0))
    action: str = 'reach'
    w_p: float = float('nan')
    w_v: float = float('nan')
    iterations: int = 0
    kkt_error: float = float('nan')
    method: str = 'cubic'
    starts: int = 1

    @property
    def scaled_position_error(self):
        """Return |e(tf) - c| / |e(0) - c|, the quantity of Fig. 2.2 and Table 2.1."""
        start = np.linalg.norm(self.hand[0] - self.target)
        return float(np.linalg.norm(self.hand[-1] - self.target) / max(start, 1e-12))

    @property
    def final_hand_speed(self):
        """Return the final hand speed |de/dt| at tf, m/s (Fig. 2.3)."""
        return float(np.linalg.norm(self.hand_velocity[-1]))

    @property
    def final_hand_velocity_x(self):
        """Return the final hand velocity along +x, m/s (Table 2.2)."""
        return float(self.hand_velocity[-1, 0])

    @property
    def peak_hand_speed(self):
        """Return the largest hand speed on the grid, m/s."""
        return float(np.max(np.linalg.norm(self.hand_velocity, axis=-1)))

    def summary(self):
        """Return the scalar figures of the solution as a dict of plain floats."""
        return {
            'success': bool(self.success), 'message': self.message, 'tf': float(self.tf),
            'cost': float(self.cost), 'cost_terms': dict(self.cost_terms),
            'scaled_position_error': self.scaled_position_error,
            'final_hand_speed': self.final_hand_speed,
            'final_hand_velocity_x': self.final_hand_velocity_x,
            'peak_hand_speed': self.peak_hand_speed, 'solve_ms': float(self.solve_ms),
            'iterations': int(self.iterations), 'kkt_error': float(self.kkt_error),
        }


@dataclass(frozen=True)
class CubicFit:
    """
    A motion of the forward solver's cubic family (sec. 2.1.1).

    A forward solution, or the least-squares cubic of an observed segment
    (:mod:`ocr_nodes.core.ioc.cubic_fit`).

    Attributes
    ----------
    q0, qd0 : numpy.ndarray
        (nq,) start state of the cubic.
    z : numpy.ndarray
        (2 nq + 1,) decision vector (b2, b3, t_f) of q(s) = q0 + qd0 t_f s + b2 s^2 + b3 s^3.
    rms : numpy.ndarray
        (nq,) RMS deviation of the samples from the cubic, rad.

    """

    q0: np.ndarray
    qd0: np.ndarray
    z: np.ndarray
    rms: np.ndarray

    @property
    def tf(self):
        """Duration t_f, s."""
        return float(self.z[-1])

    def evaluate(self, t):
        """
        Angles, velocities and accelerations of the cubic at times t (from its start).

        Parameters
        ----------
        t : array_like
            (N,) times in s, 0 at the start of the segment.

        Returns
        -------
        tuple of numpy.ndarray
            q, qd, qdd, each (N, nq).

        """
        nq = self.q0.shape[0]
        tf = self.tf
        s = np.asarray(t, dtype=float)[:, None] / tf
        b2, b3 = self.z[:nq], self.z[nq:2 * nq]
        q = self.q0 + self.qd0 * tf * s + b2 * s ** 2 + b3 * s ** 3
        qd = self.qd0 + (2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf
        qdd = (2.0 * b2 + 6.0 * b3 * s) / tf ** 2 + 0.0 * s
        return q, qd, qdd
