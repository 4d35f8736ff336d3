"""A solved (or failed) forward problem: grid trajectory, hand path, cost terms, report."""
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
