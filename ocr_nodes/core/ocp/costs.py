"""
Cost primitives of the forward optimal control problems (thesis ch. 2).

Every action is a cost of the form of eq. (2.1),

    J = h_psi(x(tf)) + 1/2 int_0^tf u^T R u dt,        R = I,

discretised on M equally spaced points as in eq. (2.3) (trapezoidal rule, Delta = tf/(M-1)):

    J = h_psi(x_M) + Delta/2 * sum_k c_k 1/2 |u_k|^2,   c = (1/2, 1, ..., 1, 1/2).

The terminal cost is a weighted sum of named features, which is what inverse optimal control
(ch. 3) estimates:

* reach, eq. (2.7):  h = w_p * 1/2 |e(x_f) - c|^2 + w_v * 1/2 |qd_f|^2
  (``position`` and ``velocity``: the final joint angular velocities, not the hand's);
* punch, eq. (2.8):  h = w_p * 1/2 |e(x_f) - c|^2 + w_v * (-1/2 sgn(ed_x) ed_x^2)
  (``velocity`` rewards a large final hand velocity along +x, ed_x of eq. (B.2)).

The third named term, ``energy``, has the fixed weight 1 (R = I). Feature expressions are
written once for CasADi symbols (SX or MX) and for numbers, so the same code defines the
solvers' objective and the reported cost terms.
"""
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

TERM_NAMES = ('position', 'velocity', 'energy')


def trapezoid_weights(n_points):
    """
    Return the trapezoidal-rule coefficients c_k of the energy sum in eq. (2.3).

    Parameters
    ----------
    n_points : int
        Number of grid points M (>= 2).

    Returns
    -------
    numpy.ndarray
        (M,) array (1/2, 1, ..., 1, 1/2); the energy is Delta/2 * sum_k c_k |u_k|^2 with
        Delta = tf / (M - 1), i.e. Delta/4 u_1^T u_1 + sum Delta/2 u_k^T u_k + Delta/4 u_M^T u_M.

    """
    if n_points < 2:
        raise ValueError('the grid needs at least two points')
    c = np.ones(n_points)
    c[0] = c[-1] = 0.5
    return c


#: energy quadratures of the cubic plans: the thesis's rule on M uniform points, or Gauss-Legendre
QUADRATURES = ('trapezoid', 'gauss')


def energy_quadrature(n_points, quadrature='trapezoid'):
    """
    Return the nodes and weights of the energy integral 1/2 int_0^tf |u|^2 dt of eq. (2.3).

    With s = t / tf in [0, 1] the energy is tf sum_k w_k |u(s_k)|^2: for the thesis's
    trapezoid on M uniform points w_k = c_k / (2 (M - 1)) (:func:`trapezoid_weights`), for
    M-point Gauss-Legendre quadrature (exact for polynomials of degree 2M - 1) w_k is a quarter
    of the rule's weight on [-1, 1].

    Parameters
    ----------
    n_points : int
        Number of nodes M.
    quadrature : {'trapezoid', 'gauss'}
        The rule.

    Returns
    -------
    s : numpy.ndarray
        (M,) nodes in [0, 1] (for the trapezoid 0 and 1 included).
    weights : numpy.ndarray
        (M,) w_k.
    interior : numpy.ndarray
        The nodes strictly inside (0, 1), where the path bounds of a plan are imposed.

    """
    if quadrature not in QUADRATURES:
        raise ValueError(f'quadrature must be one of {QUADRATURES}, not {quadrature!r}')
    m = int(n_points)
    if quadrature == 'gauss':
        if m < 1:
            raise ValueError('Gauss-Legendre quadrature needs at least one node')
        nodes, weights = np.polynomial.legendre.leggauss(m)
        s = 0.5 * (nodes + 1.0)
        return s, 0.25 * weights, s
    s = np.linspace(0.0, 1.0, m)
    return s, trapezoid_weights(m) / (2.0 * (m - 1)), s[1:-1]


def energy_term(u, tf):
    """
    Evaluate the discretised control energy of eq. (2.3) with R = I.

    Parameters
    ----------
    u : array_like
        (..., M, nq) joint torques at the grid points, N m.
    tf : float or array_like
        Final time(s) in seconds, broadcast against the leading axes of ``u``.

    Returns
    -------
    numpy.ndarray or float
        Delta/2 * sum_k c_k |u_k|^2 with Delta = tf/(M-1), in N^2 m^2 s.

    """
    u = np.asarray(u, dtype=float)
    n_points = u.shape[-2]
    c = trapezoid_weights(n_points)
    delta = np.asarray(tf, dtype=float) / (n_points - 1)
    return 0.5 * delta * np.einsum('...k,...kj,...kj->...', c, u, u)


def weights_from_log10(log_wp, log_wv):
    """
    Return the weights (w_p, w_v) of log10 weights, the coordinates of the thesis's grids.

    Parameters
    ----------
    log_wp, log_wv : float
        log10 w_p and log10 w_v.

    Returns
    -------
    tuple of float
        (10^log_wp, 10^log_wv).

    """
    return float(10.0 ** log_wp), float(10.0 ** log_wv)


@dataclass(frozen=True)
class ParameterLayout:
    """
    The parameter vector p = (x0, c, w_p, w_v) of the compiled forward problems.

    Start state, target and weights are parameters of the compiled functions (so one build
    serves every problem of an arm and action); this is their one layout.

    Attributes
    ----------
    nq : int
        Number of joints (x0 has 2 nq entries).
    nc : int
        Dimension of the target c (3 for the 3D arm, 2 for the planar arm).

    """

    nq: int
    nc: int

    @property
    def size(self):
        """Return the length of p, 2 nq + nc + 2."""
        return 2 * self.nq + self.nc + 2

    def split(self, p):
        """
        Return the parts (x0, c, w_p, w_v) of a parameter vector (CasADi symbol or array).

        Parameters
        ----------
        p : casadi.SX, casadi.MX or numpy.ndarray
            (size,) parameter vector.

        Returns
        -------
        tuple
            x0 (2 nq), c (nc), w_p, w_v.

        """
        n_x, nc = 2 * self.nq, self.nc
        return p[:n_x], p[n_x:n_x + nc], p[n_x + nc], p[n_x + nc + 1]

    def rows(self, x0, target, w_p, w_v):
        """
        Stack parameter rows for a batch of problems.

        Parameters
        ----------
        x0 : numpy.ndarray
            (N, 2 nq) start states.
        target : numpy.ndarray
            (N, nc) targets.
        w_p, w_v : numpy.ndarray
            (N,) weights.

        Returns
        -------
        numpy.ndarray
            (N, size) rows p = (x0, c, w_p, w_v).

        """
        return np.hstack([x0, target, np.asarray(w_p, dtype=float)[:, None],
                          np.asarray(w_v, dtype=float)[:, None]])


def _sumsqr(v):
    if isinstance(v, (ca.SX, ca.MX)):
        return ca.sumsqr(v)
    return float(np.sum(np.square(np.asarray(v, dtype=float))))


@dataclass(frozen=True)
class _TerminalCost:
    """Common part of the reach and punch primitives (weights and named terms)."""

    w_p: float = 1.0
    w_v: float = 1.0

    action: ClassVar[str] = ''
    term_names: ClassVar[tuple] = TERM_NAMES

    def __post_init__(self):
        if not (np.isfinite(self.w_p) and np.isfinite(self.w_v)):
            raise ValueError('cost weights must be finite')
        if self.w_p < 0.0 or self.w_v < 0.0:
            raise ValueError('cost weights must be non-negative')

    def terms(self, arm, x_f, target, u, tf):
        """
        Evaluate the weighted named cost terms of a discretised trajectory.

        Parameters
        ----------
        arm : Arm3D or Arm2D
            Arm model (uses ``f_fk`` and ``f_hand_vel``).
        x_f : array_like
            (2 nq,) final state x_M = (q, qd).
        target : array_like
            Target hand position c (3 for the 3D arm, (x, z) for the planar arm), m.
        u : array_like
            (M, nq) torques at the grid points, N m.
        tf : float
            Final time, s.

        Returns
        -------
        dict
            {'position', 'velocity', 'energy'} -> weighted value; they add up to J of
            eq. (2.3) with h from eq. (2.7) or (2.8).

        """
        phi = [float(v) for v in self.features(arm, np.asarray(x_f, dtype=float),
                                               np.asarray(target, dtype=float))]
        values = (self.w_p * phi[0], self.w_v * phi[1], float(energy_term(u, tf)))
        return {name: float(v) for name, v in zip(self.term_names, values)}

    @staticmethod
    def features(arm, x_f, target):
        """Return the unweighted terminal features, [position, velocity] (subclasses)."""
        raise NotImplementedError


@dataclass(frozen=True)
class ReachCost(_TerminalCost):
    """
    Reaching primitive, eq. (2.7).

    w_p: weight on the terminal hand position error 1/2 |e(x_f) - c|^2;
    w_v: weight on the terminal joint angular velocities 1/2 |[0 I] x_f|^2;
    the control energy has R = I.
    """

    action: ClassVar[str] = 'reach'

    @staticmethod
    def features(arm, x_f, target):
        """
        Return the unweighted terminal features of eq. (2.7).

        Parameters
        ----------
        arm : Arm3D or Arm2D
            Arm model; ``arm.f_fk`` gives the hand position e(q) (eq. (A.5) or (B.1)).
        x_f : casadi.SX, casadi.MX or numpy.ndarray
            (2 nq,) final state (q, qd).
        target : casadi.SX, casadi.MX or numpy.ndarray
            Target hand position c, m.

        Returns
        -------
        list
            [1/2 |e(q_f) - c|^2, 1/2 |qd_f|^2].

        """
        nq = arm.nq
        q, qd = x_f[:nq], x_f[nq:2 * nq]
        err = arm.f_fk(q) - target
        return [0.5 * _sumsqr(err), 0.5 * _sumsqr(qd)]


@dataclass(frozen=True)
class PunchCost(_TerminalCost):
    """
    Punching primitive, eq. (2.8).

    w_p: weight on the terminal hand position error 1/2 |e(x_f) - c|^2;
    w_v: weight on the signed squared final hand velocity along +x,
    -1/2 sgn(ed_x) ed_x^2 (a reward for hitting hard forwards); R = I.
    """

    action: ClassVar[str] = 'punch'

    @staticmethod
    def features(arm, x_f, target):
        """
        Return the unweighted terminal features of eq. (2.8).

        Parameters
        ----------
        arm : Arm3D or Arm2D
            Arm model; ``arm.f_fk`` and ``arm.f_hand_vel`` (eqs. (B.1), (B.2)).
        x_f : casadi.SX, casadi.MX or numpy.ndarray
            (2 nq,) final state (q, qd).
        target : casadi.SX, casadi.MX or numpy.ndarray
            Target hand position c, m.

        Returns
        -------
        list
            [1/2 |e(q_f) - c|^2, -1/2 sgn(ed_x) ed_x^2]; the second is written
            -1/2 ed_x |ed_x|, which is continuously differentiable.

        """
        nq = arm.nq
        q, qd = x_f[:nq], x_f[nq:2 * nq]
        err = arm.f_fk(q) - target
        vx = arm.f_hand_vel(q, qd)[0]
        if isinstance(vx, (ca.SX, ca.MX)):
            vel = -0.5 * vx * ca.fabs(vx)
        else:
            vx = float(vx)
            vel = -0.5 * vx * abs(vx)
        return [0.5 * _sumsqr(err), vel]


COSTS = {'reach': ReachCost, 'punch': PunchCost}


def cost_class(action):
    """
    Return the cost primitive class of an action name.

    Parameters
    ----------
    action : str
        'reach' (eq. (2.7)) or 'punch' (eq. (2.8)).

    Returns
    -------
    type
        ``ReachCost`` or ``PunchCost``.

    """
    try:
        return COSTS[action]
    except KeyError:
        raise ValueError(f'unknown action {action!r}; expected one of {sorted(COSTS)}') from None
