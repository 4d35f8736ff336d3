"""
The cubic transcription of the forward optimal control problem (thesis sec. 2.1.1).

The free-final-time problem of eq. (2.1) is discretised on M points of normalised time,
with the cost of eq. (2.3)

    J = h_psi(x_M) + Delta/4 u_1^T u_1 + sum_{k=2}^{M-1} Delta/2 u_k^T u_k + Delta/4 u_M^T u_M

and h_psi of eq. (2.7) (reach) or (2.8) (punch), R = I (or M Gauss-Legendre nodes,
``quadrature='gauss'``). Every joint angle is a cubic polynomial of normalised time
s = t/tf in [0, 1] that starts at the given state, written in endpoint (Hermite) form, the
same cubic family as q0 + qd0 tf s + b2 s^2 + b3 s^3:

    q(s) = q0 + v0 s + (3 D - 2 v0 - v1) s^2 + (-2 D + v0 + v1) s^3,
    D = q_f - q0,  v0 = qd0 tf,  v1 = qd_f tf,

so the decision vector is z = (q_f, qd_f, log tf) with 2 nq + 1 entries (the final state and
the log duration). States at the grid points follow analytically, the torques come from the
inverse dynamics u_k = M(q_k) qdd_k + C(q_k, qd_k) qd_k + N(q_k) (eq. (A.17)/(B.3)), so the
continuous dynamics (2.2) hold exactly. As in sec. 2.1.1, loose bounds are imposed on the
states: joint ranges and |qd| <= qd_bound, on z itself (final state, and tf_min <= tf <=
tf_max) and at the interior grid points (:class:`~ocr_nodes.core.ocp.path_bounds.PathBounds`).
The endpoint form makes warm starts natural: after a time step dt the rest of a plan is the
cubic with the same final state and tf - dt (:meth:`CubicOCP.shift`), which is what the
receding-horizon solves of eq. (4.3) need.

:class:`CubicOCP` is the problem: its parameters, compiled derivatives, bounds and
trajectories. The method that solves it is :class:`~ocr_nodes.core.ocp.newton.ExactSolver`
(``CubicOCP.solver``; :meth:`CubicOCP.solve` is its front door), started from
:mod:`~ocr_nodes.core.ocp.starts`.

The per-grid-point energy term (with its gradient and Hessian in z) is one small CasADi
function, mapped over the grid with a summing reduction and added to the terminal term; the
whole derivative graph, and the objective, are generated as C once per arm (``-O3``, cached
on disk, :mod:`ocr_nodes.core.codegen`) and called on preallocated arrays
(:class:`~ocr_nodes.core.codegen.BufferedFunction`): 9 and 1 us a call for the 3D arm at 6
Gauss points, against 48 and 31 us through CasADi's converting call of the mapped,
interpreted graph (the exact solver's Newton iterations are mostly these calls). Without a
C compiler the same derivatives are evaluated by CasADi's virtual machine.
"""
import math

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import buffered, compile_fast_library, load_function
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.ocp.costs import cost_class, energy_quadrature, ParameterLayout
from ocr_nodes.core.ocp.grid_lanes import LaneDerivatives, MIN_POINTS as LANES_MIN_POINTS
from ocr_nodes.core.ocp.newton import ExactSolver
from ocr_nodes.core.ocp.path_bounds import PathBounds
from ocr_nodes.core.ocp.solution import ForwardSolution


DEFAULT_TF_BOUNDS = (0.05, 4.0)
#: loose joint-angle bounds (rad) on the final posture, by number of joints: 3D arm
#: (thz, thy, thx, the) around the hanging posture (0, 0, pi/2, 0); planar arm (th1, th2)
#: around hanging (pi/2, 0). They exclude full turns and a hyperextended elbow.
DEFAULT_JOINT_BOUNDS = {
    4: ((-0.5 * np.pi, -np.pi, -0.5 * np.pi, 0.0), (0.5 * np.pi, 1.0, 0.5 * np.pi + 0.8, 2.6)),
    2: ((0.5 * np.pi - 1.0, 0.0), (1.5 * np.pi, 2.6)),
}
#: bound on the joint angular velocities (rad/s), by action. For reaching it is loose (the
#: fastest reaches of the w_p-w_v grid peak near 6 rad/s at the elbow). For punching it is
#: what limits the swinging countermovement at high w_v: the thesis reports a plateau of
#: 5.25-5.54 m/s for every w_p (Table 2.2), the signature of an active state bound whose
#: value it does not give; with |qd_i| <= 5 rad/s the planar arm's fastest forward hand
#: speed (straight arm, both joints at the bound) is 1.145 * 5 = 5.7 m/s for H = 1.65 m.
DEFAULT_QD_BOUND = {'reach': 20.0, 'punch': 5.0}
#: the families of plans between a start state and the end state z: 'joint' (the joints'
#: cubics of sec. 2.1.1) and 'hand' (the hand's and the elbow swivel's cubics, the joints by
#: inverse kinematics: :mod:`ocr_nodes.core.ocp.hand_path`, 3D arm only)
PATH_FAMILIES = ('joint', 'hand')


# ---------------------------------------------------------------------------- helpers
def cubic_coefficients(x0, z, nq):
    """
    Power-basis coefficients of the endpoint-form cubic, q(s) = q0 + v0 s + b2 s^2 + b3 s^3.

    Parameters
    ----------
    x0 : array_like
        (..., 2 nq) start state(s) (q0, qd0).
    z : array_like
        (..., 2 nq + 1) decision vector(s) (q_f, qd_f, log tf).
    nq : int
        Number of joints.

    Returns
    -------
    tuple of numpy.ndarray
        q0, v0 = qd0 tf, b2 = 3 D - 2 v0 - v1, b3 = -2 D + v0 + v1 (each (..., nq)),
        with D = q_f - q0 and v1 = qd_f tf, and tf (...,).

    """
    x0 = np.asarray(x0, dtype=float)
    z = np.asarray(z, dtype=float)
    tf = np.exp(z[..., -1])
    q0, qd0 = x0[..., :nq], x0[..., nq:2 * nq]
    v0 = qd0 * tf[..., None]
    v1 = z[..., nq:2 * nq] * tf[..., None]
    d = z[..., :nq] - q0
    return q0, v0, 3.0 * d - 2.0 * v0 - v1, -2.0 * d + v0 + v1, tf


def _evaluate_cubic(q0, v0, b2, b3, tf, s):
    """q, qd, qdd of power-basis coefficients at normalised times s (broadcast)."""
    tf = tf[..., None]
    q = q0 + s * (v0 + s * (b2 + s * b3))
    qd = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf
    qdd = (2.0 * b2 + 6.0 * s * b3) / tf ** 2
    return q, qd, qdd


def cubic_states(x0, z, s, nq):
    """
    Evaluate the endpoint-form cubic of one decision vector on a grid of normalised times.

    Parameters
    ----------
    x0 : array_like
        (2 nq,) start state (q0, qd0).
    z : array_like
        (2 nq + 1,) decision vector (q_f, qd_f, log tf).
    s : array_like
        (K,) normalised times t/tf in [0, 1].
    nq : int
        Number of joints.

    Returns
    -------
    tuple
        q, qd, qdd (K, nq) and tf (float).

    """
    q0, v0, b2, b3, tf = cubic_coefficients(x0, z, nq)
    s = np.asarray(s, dtype=float)[:, None]
    q, qd, qdd = _evaluate_cubic(q0, v0, b2, b3, np.asarray(tf), s)
    return q, qd, qdd, float(tf)


def state_at_sx(x0, z, dt, nq):
    """Planned state at dt (``CubicOCP.state_at``, clipped to tf) of the joints' cubic, SX."""
    q, qd, _, _ = _cubic_sym(x0, z, ca.fmin(ca.fmax(dt / ca.exp(z[-1]), 0.0), 1.0), nq)
    return ca.vertcat(q, qd)


def _cubic_sym(x0, z, s, nq):
    """Symbolic (SX) version of :func:`cubic_states` for one scalar s."""
    tf = ca.exp(z[2 * nq])
    q0, qd0 = x0[:nq], x0[nq:2 * nq]
    v0 = qd0 * tf
    v1 = z[nq:2 * nq] * tf
    d = z[:nq] - q0
    b2 = 3.0 * d - 2.0 * v0 - v1
    b3 = -2.0 * d + v0 + v1
    q = q0 + s * (v0 + s * (b2 + s * b3))
    qd = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf
    qdd = (2.0 * b2 + 6.0 * s * b3) / tf ** 2
    return q, qd, qdd, tf


# ---------------------------------------------------------------------------- cubic OCP
#: points of a solution's reported trajectory under a Gauss rule (the thesis's grid)
TRAJECTORY_POINTS = THESIS_GRID_POINTS


class CubicOCP:
    """
    Forward optimal control with cubic joint-angle trajectories (sec. 2.1.1).

    Built once per arm, action and grid size; start state, target and weights are
    parameters of the compiled functions, so :meth:`solve` only evaluates them.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (uses ``nq``, ``f_fk``, ``f_hand_vel``, ``f_id`` and the numpy ``fk``,
        ``hand_velocity``).
    action : str
        'reach' (eq. (2.7)) or 'punch' (eq. (2.8)).
    M : int
        Number of grid points of eq. (2.3) (101 in the thesis).
    quadrature : str
        'trapezoid' (the thesis's rule on M uniform points, default) or 'gauss': the
        energy integral of eq. (2.3) by M-point Gauss-Legendre quadrature (exact for
        polynomials of degree 2M - 1; for the smooth torques of a cubic path, 6 points are
        closer to the 101-point trapezoid than 11 trapezoid points), the path bounds at
        the same M interior nodes.
    tf_bounds : tuple of float
        Bounds (tf_min, tf_max) on the final time, s.
    path : str
        The family of plans between the start state and z (``PATH_FAMILIES``): 'joint',
        the joints' cubics above (sec. 2.1.1), or 'hand': the hand position and the elbow's
        swivel angle are the cubics and the joints follow by inverse kinematics
        (:class:`~ocr_nodes.core.ocp.hand_path.HandPath`; 3D arm only; same z, costs,
        torques and bounds, the path bounds at the same nodes). :meth:`shift` is then a warm
        start, not the exact tail of the plan (the swivel is measured from each plan's start
        posture).
    joint_bounds : tuple of array_like, optional
        (lower, upper) bounds on the final joint angles q_f, rad (default
        ``DEFAULT_JOINT_BOUNDS[nq]``); None entries mean unbounded.
    qd_bound : float, optional
        Bound on the joint angular velocities |qd| at the grid points (final state included),
        rad/s (default ``DEFAULT_QD_BOUND[action]``).
    use_compiler : str or bool
        'auto' (compile the per-point derivatives to C when a compiler is available),
        True (same, but raise when compilation fails) or False (CasADi virtual machine).
    max_iter : int
        Newton iterations per start.
    gtol : float
        Convergence tolerance on the projected gradient, relative to max(1, |J|).

    Attributes
    ----------
    nz : int
        Length of the decision vector z = (q_f, qd_f, log tf), 2 nq + 1.
    compiled : bool
        Whether the compiled derivatives and objective are in use.

    """

    def __init__(self, arm, action='reach', M=THESIS_GRID_POINTS, tf_bounds=DEFAULT_TF_BOUNDS,
                 joint_bounds=None, qd_bound=None, use_compiler='auto',
                 max_iter=100, gtol=1e-8, quadrature='trapezoid', path='joint'):
        if M < 3:
            raise ValueError('M must be at least 3')
        self.s_grid, self._energy_w, path_points = energy_quadrature(M, quadrature)
        self.quadrature = quadrature
        if path not in PATH_FAMILIES:
            raise ValueError('path must be one of %s, not %r' % (', '.join(PATH_FAMILIES), path))
        #: the family of plans between the start and the end state (``PATH_FAMILIES``)
        self.path_family = path
        self._hand_path = None
        if path == 'hand':
            from ocr_nodes.core.ocp.hand_path import HandPath
            self._hand_path = HandPath(arm)
        if not 0.0 < tf_bounds[0] < tf_bounds[1]:
            raise ValueError('tf bounds must satisfy 0 < tf_min < tf_max')
        self.arm = arm
        self.action = action
        self.cost_cls = cost_class(action)
        self.M = int(M)
        self.nq = int(arm.nq)
        self.nz = 2 * self.nq + 1
        self.tf_bounds = (float(tf_bounds[0]), float(tf_bounds[1]))
        if joint_bounds is None:
            joint_bounds = DEFAULT_JOINT_BOUNDS.get(self.nq, (None, None))
        q_lo = np.full(self.nq, -np.inf) if joint_bounds[0] is None else np.asarray(
            joint_bounds[0], dtype=float)
        q_hi = np.full(self.nq, np.inf) if joint_bounds[1] is None else np.asarray(
            joint_bounds[1], dtype=float)
        if q_lo.shape != (self.nq,) or q_hi.shape != (self.nq,) or np.any(q_lo >= q_hi):
            raise ValueError('joint bounds must be two increasing vectors of length nq')
        self.qd_bound = float(DEFAULT_QD_BOUND[action] if qd_bound is None else qd_bound)
        #: box on z = (q_f, qd_f, log tf)
        self.z_lower = np.concatenate([q_lo, np.full(self.nq, -self.qd_bound),
                                       [np.log(self.tf_bounds[0])]])
        self.z_upper = np.concatenate([q_hi, np.full(self.nq, self.qd_bound),
                                       [np.log(self.tf_bounds[1])]])
        self.path = PathBounds(path_points, self.nq, self._hand_path, bool(use_compiler))
        self.nc = int(arm.f_fk.size1_out(0))
        #: the parameter vector p = (x0, c, w_p, w_v) of the compiled functions
        self.layout = ParameterLayout(self.nq, self.nc)
        self.n_params = self.layout.size
        self.compiled = False
        self._build(use_compiler)
        #: the method that solves this problem (:class:`ExactSolver`)
        self.solver = ExactSolver(self, max_iter=max_iter, gtol=gtol)
        #: J, g, H with the grid points in SIMD lanes, for the C drivers (None: not built,
        #: as for fewer than ``grid_lanes.MIN_POINTS`` points)
        self.lane_derivatives = None
        if self.compiled:
            if self.M >= LANES_MIN_POINTS:
                self.lane_derivatives = LaneDerivatives(self)
            # its C driver now, not in the first solve (a timed loop must not compile)
            self.solver.driver()

    # ------------------------------------------------------------------ construction
    def _build(self, compile_mode):
        nq, nz = self.nq, self.nz
        z = ca.SX.sym('z', nz)
        p = ca.SX.sym('p', self.n_params)
        x0, target, w_p, w_v = self.layout.split(p)
        # terminal cost h(x_M): x_M = (q_f, qd_f) = z[:2 nq]
        phi = self.cost_cls.features(self.arm, z[:2 * nq], target)
        h = w_p * phi[0] + w_v * phi[1]
        # energy of eq. (2.3), written per grid point: w_k tf |u_k|^2, w_k = c_k / (2 (M-1))
        s = ca.SX.sym('s')
        wk = ca.SX.sym('wk')
        q, qd, qdd, tf = self._plan_sx(x0, z, s)
        e_k = wk * tf * ca.sumsqr(self.arm.f_id(q, qd, qdd))
        point = ca.Function('ocr_cubic_point', [z, x0, s, wk],
                            [e_k, ca.gradient(e_k, z), ca.densify(ca.hessian(e_k, z)[0])])
        # the whole objective as one SX graph (objective-only evaluations, VM fallback)
        energy = 0
        for k in range(self.M):
            energy += point(z, x0, float(self.s_grid[k]), float(self._energy_w[k]))[0]
        objective = energy + h
        self.f_objective = ca.Function('cubic_objective', [z, p], [objective], ['z', 'p'], ['J'])
        self.f_terms = ca.Function('cubic_terms', [z, p], [w_p * phi[0], w_v * phi[1], energy],
                                   ['z', 'p'], ['position', 'velocity', 'energy'])
        terminal = ca.Function('cubic_terminal', [z, p],
                               [h, ca.gradient(h, z), ca.densify(ca.hessian(h, z)[0])])
        #: the per-point energy term and the terminal term with their derivatives in z, as
        #: SX functions (the lane derivatives, :mod:`~ocr_nodes.core.ocp.grid_lanes`)
        self.point_graph, self.terminal_graph = point, terminal
        # derivatives: the per-point function mapped over the grid (a loop in the generated
        # C, so its size does not grow with M) plus the terminal term
        mapped = point.map('ocr_cubic_points', 'serial', self.M, [0, 1], [0, 1, 2])
        zm = ca.MX.sym('z', nz)
        pm = ca.MX.sym('p', self.n_params)
        x0m = self.layout.split(pm)[0]
        e_sum, g_sum, h_sum = mapped(zm, x0m, ca.DM(self.s_grid).T,
                                     ca.DM(self._energy_w).T)
        ht, gt, hht = terminal(zm, pm)
        #: (J, g, H) of (z, p) as a graph of SX functions, for mapped and compiled copies
        self.derivatives_graph = ca.Function('ocr_cubic_derivatives', [zm, pm],
                                             [e_sum + ht, g_sum + gt, h_sum + hht])
        # the objective alone the same way (its C stays small for M = 101 too)
        point_value = ca.Function('ocr_cubic_point_value', [z, x0, s, wk], [e_k])
        e_val = point_value.map('ocr_cubic_point_values', 'serial', self.M, [0, 1], [0])(
            zm, x0m, ca.DM(self.s_grid).T, ca.DM(self._energy_w).T)
        value_graph = ca.Function('ocr_cubic_objective', [zm, pm],
                                  [e_val + ca.Function('h', [z, p], [h])(zm, pm)])
        #: J of (z, p) as the same kind of graph (the Newton tier's generated C)
        self.objective_graph = value_graph
        self.f_derivatives = self.derivatives_graph
        self._objective_call = self._derivatives_call = None
        #: paths of the compiled derivatives and objective (None: not compiled); other
        #: generated code calls them there (the Newton tier's driver)
        self.derivatives_library = self.objective_library = None
        #: another family's planned state (x0, z, dt) -> x as a graph and its compiled
        #: library (None for the joints' cubic, which the generated solvers write out)
        self.state_graph = self.state_library = None
        if self._hand_path is not None:
            xs, zs, ts = ca.SX.sym('x0', 2 * nq), ca.SX.sym('z', nz), ca.SX.sym('dt')
            self.state_graph = ca.Function('ocr_hand_state_at', [xs, zs, ts],
                                           [self.state_at_sx(xs, zs, ts)])
        if compile_mode:
            self.derivatives_library = compile_fast_library(self.derivatives_graph)
            self.objective_library = compile_fast_library(value_graph)
            derivatives = load_function(self.derivatives_graph.name(), self.derivatives_library)
            value = load_function(value_graph.name(), self.objective_library)
            if (derivatives is None or value is None) and compile_mode is True:
                raise RuntimeError('could not compile the derivatives (no C compiler?)')
            if derivatives is not None and value is not None:
                self.compiled = True
                self.f_derivatives = derivatives
                self._derivatives_call = buffered(derivatives)
                self._objective_call = buffered(value)
                # the path term too, here and not in the first constrained solve (a timed
                # loop, e.g. the inverse fit's budget, must not pay for a compile)
                self.path._compiled_augmentation()
                if self._hand_path is not None:
                    self._hand_path.build_compiled()
                    self.state_library = compile_fast_library(self.state_graph)
        qs = ca.SX.sym('q', nq)
        self._f_fk_jac = ca.Function('fk_jac', [qs], [self.arm.f_fk(qs),
                                                      ca.jacobian(self.arm.f_fk(qs), qs)])

    # ------------------------------------------------------------------ parameters
    def params_vector(self, x0, target, w_p, w_v):
        """
        Stack the parameters of the compiled functions.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        target : array_like
            Target hand position c, m.
        w_p, w_v : float
            Weights of eq. (2.7)/(2.8).

        Returns
        -------
        numpy.ndarray
            (2 nq + nc + 2,) vector p = (x0, c, w_p, w_v).

        """
        x0 = np.asarray(x0, dtype=float).ravel()
        target = np.asarray(target, dtype=float).ravel()
        if x0.shape[0] != 2 * self.nq:
            raise ValueError(f'x0 must have {2 * self.nq} entries, got {x0.shape[0]}')
        if target.shape[0] != self.nc:
            raise ValueError(f'target must have {self.nc} entries, got {target.shape[0]}')
        if not (np.isfinite(x0).all() and np.isfinite(target).all()):
            raise ValueError('start state and target must be finite')
        if not (math.isfinite(w_p) and math.isfinite(w_v)) or w_p < 0 or w_v < 0:
            raise ValueError('weights must be finite and non-negative')
        return self.layout.rows(x0[None, :], target[None, :], [float(w_p)], [float(w_v)])[0]

    # ------------------------------------------------------------------ evaluation
    def objective(self, z, x0, target, w_p, w_v):
        """Objective J(z) of eq. (2.3) for a decision vector (float)."""
        return self._objective(np.asarray(z, dtype=float),
                               self.params_vector(x0, target, w_p, w_v))

    def derivatives(self, z, x0, target, w_p, w_v):
        """
        Objective, gradient and Hessian with respect to z.

        Returns
        -------
        tuple
            (J float, g (nz,), H (nz, nz)).

        """
        return self._derivatives(np.asarray(z, dtype=float),
                                 self.params_vector(x0, target, w_p, w_v))

    def _derivatives(self, z, p):
        if self._derivatives_call is not None:
            j, g, h = self._derivatives_call(z, p)
            return float(j[0]), g.copy(), h.reshape(self.nz, self.nz).T.copy()
        j, g, h = self.f_derivatives(z, p)
        return float(j), np.asarray(g).ravel(), np.asarray(h)

    def _objective(self, z, p):
        if self._objective_call is not None:
            return float(self._objective_call(z, p)[0][0])
        return float(self.f_objective(z, p))

    def derivatives_rows(self, z, p):
        """
        Objectives, gradients and Hessians of many problems, one compiled call each.

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows (:meth:`params_vector`).

        Returns
        -------
        (numpy.ndarray, numpy.ndarray, numpy.ndarray)
            J (N,), g (N, nz), H (N, nz, nz).

        """
        n = z.shape[0]
        j, g, h = np.empty(n), np.empty((n, self.nz)), np.empty((n, self.nz, self.nz))
        for i in range(n):
            j[i], g[i], h[i] = self._derivatives(z[i], p[i])
        return j, g, h

    def objective_rows(self, z, p):
        """
        Objectives of many problems (see :meth:`derivatives_rows`).

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows.

        Returns
        -------
        numpy.ndarray, shape (N,)

        """
        return np.array([self._objective(z[i], p[i]) for i in range(z.shape[0])], dtype=float)

    def kkt_error(self, z, x0, target, w_p, w_v):
        """
        First-order optimality measure of the box-constrained problem.

        The infinity norm of the projected gradient: components of the gradient of J that
        push a variable sitting at a bound of the box on z further out are dropped (their
        negatives are the bound multipliers). Path-bound multipliers are not included: where
        interior-point bounds are active, ``ForwardSolution.kkt_error`` (the projected
        gradient of the Lagrangian) is the measure.
        """
        z = np.asarray(z, dtype=float)
        _, g, _ = self.derivatives(z, x0, target, w_p, w_v)
        return float(np.max(np.abs(self._project(z, g))))

    def _project(self, z, g):
        """Projected gradient: zero where z sits at a bound and g points out of the box."""
        tol = 1e-12 * np.maximum(1.0, np.abs(z))
        at_lo = (z <= self.z_lower + tol) & (g > 0.0)
        at_hi = (z >= self.z_upper - tol) & (g < 0.0)
        return np.where(at_lo | at_hi, 0.0, g)

    def clip(self, z):
        """Project decision vector(s) onto the box of bounds."""
        return np.clip(z, self.z_lower, self.z_upper)

    def shift(self, z, dt):
        """
        Warm start for a solve started ``dt`` later on the same plan (receding horizon).

        The rest of the cubic of ``z`` after ``dt`` is the cubic with the same final state
        and duration tf - dt, i.e. the same z with log(tf - dt) (kept >= tf_min).

        Parameters
        ----------
        z : array_like
            (nz,) or (N, nz) decision vectors.
        dt : float
            Time advanced along the plan, s.

        Returns
        -------
        numpy.ndarray
            Shifted decision vectors, same shape.

        """
        z = np.array(z, dtype=float, copy=True)
        tf = np.exp(z[..., -1])
        z[..., -1] = np.log(np.maximum(tf - float(dt), self.tf_bounds[0]))
        return self.clip(z)

    def path_bounds_for(self, x0):
        """
        Interior-point state bounds of a solve, relaxed to contain the start state.

        Parameters
        ----------
        x0 : numpy.ndarray
            (2 nq,) start state, or (N, 2 nq) start states.

        Returns
        -------
        tuple
            (lo, hi, vmax), each (nq,) (or (N, nq)): the joint bounds widened by 0.05 rad
            beyond a start angle outside them, and qd_bound widened beyond a faster start
            velocity.

        """
        nq = self.nq
        x0 = np.asarray(x0, dtype=float)
        q0, qd0 = x0[..., :nq], x0[..., nq:2 * nq]
        lo = np.minimum(self.z_lower[:nq], q0 - 0.05)
        hi = np.maximum(self.z_upper[:nq], q0 + 0.05)
        vmax = np.maximum(self.qd_bound, np.abs(qd0) + 0.05)
        return lo, hi, vmax

    # ------------------------------------------------------------------ solves
    def solve(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """Solve from a start state: :meth:`ExactSolver.solve` (a :class:`ForwardSolution`)."""
        return self.solver.solve(x0, target, w_p, w_v, warm, starts, n_random, rng)

    def solve_z(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """Solve, returning the decision vector and the report: :meth:`ExactSolver.solve_z`."""
        return self.solver.solve_z(x0, target, w_p, w_v, warm, starts, n_random, rng)

    def solve_batch(self, X0, target, w_p, w_v, warm=None, max_iter=None):
        """Receding-horizon solves from many start states: :meth:`ExactSolver.solve_batch`."""
        return self.solver.solve_batch(X0, target, w_p, w_v, warm, max_iter)

    # ------------------------------------------------------------------ trajectories
    def state_at(self, x0, z, t):
        """
        State on the planned trajectory at time t (clipped to [0, tf]).

        Parameters
        ----------
        x0 : array_like
            (2 nq,) or (N, 2 nq) start state(s).
        z : array_like
            (nz,) or (N, nz) decision vector(s).
        t : float or array_like
            Time(s) after the start, s; an array broadcasts against the leading shape of
            ``z`` (one plan at (n,) times gives (n, 2 nq) states).

        Returns
        -------
        numpy.ndarray
            (2 nq,) or (N, 2 nq) states (q, qd); (n, 2 nq) for one plan at n times.

        """
        z = np.asarray(z, dtype=float)
        x0 = np.broadcast_to(np.asarray(x0, dtype=float), z.shape[:-1] + (2 * self.nq,))
        s = np.clip(np.asarray(t, dtype=float) / np.exp(z[..., -1]), 0.0, 1.0)
        q, qd, _ = self._plan_states(x0, z, s)
        return np.concatenate([q, qd], axis=-1)

    def kinematics_at(self, x0, z, t):
        """
        Joint angles, velocities and accelerations of plans at time t (clipped to [0, tf]).

        Parameters
        ----------
        x0 : numpy.ndarray
            (N, 2 nq) start states.
        z : numpy.ndarray
            (N, nz) decision vectors.
        t : float
            Time after the start, s.

        Returns
        -------
        tuple of numpy.ndarray
            q, qd, qdd, each (N, nq).

        """
        z = np.asarray(z, dtype=float)
        s = np.clip(float(t) / np.exp(z[:, -1]), 0.0, 1.0)
        return self._plan_states(np.asarray(x0, dtype=float), z, s)

    def _plan_states(self, x0, z, s):
        """q, qd, qdd (..., nq) of plans at normalised times s (..., broadcast), numpy."""
        if self._hand_path is not None:
            return self._hand_path.evaluate(x0, z, s)
        q0, v0, b2, b3, tf = cubic_coefficients(x0, z, self.nq)
        return _evaluate_cubic(q0, v0, b2, b3, np.asarray(tf), np.asarray(s)[..., None])

    def _plan_sx(self, x0, z, s):
        """q, qd, qdd and tf of a plan at normalised time s, SX (the family's)."""
        if self._hand_path is not None:
            return self._hand_path.states(x0, z, s)
        return _cubic_sym(x0, z, s, self.nq)

    def state_at_sx(self, x0, z, dt):
        """
        :meth:`state_at` in CasADi SX, for one plan (generated solver code).

        Parameters
        ----------
        x0 : casadi.SX
            (2 nq,) start state.
        z : casadi.SX
            (nz,) decision vector.
        dt : casadi.SX or float
            Time after the start, s (clipped to [0, tf]).

        Returns
        -------
        casadi.SX
            (2 nq,) state (q, qd).

        """
        q, qd, _, _ = self._plan_sx(x0, z, ca.fmin(ca.fmax(dt / ca.exp(z[-1]), 0.0), 1.0))
        return ca.vertcat(q, qd)

    def trajectory(self, x0, z, n_points=None):
        """
        Grid trajectory of a decision vector.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        z : array_like
            (nz,) decision vector.
        n_points : int, optional
            Number of equally spaced points (default: M for the trapezoid, whose grid
            points they are; ``TRAJECTORY_POINTS`` for a Gauss rule, whose few nodes would
            miss the peak speed).

        Returns
        -------
        dict
            t, q, qd, qdd, u (n, nq) and tf.

        """
        if n_points is None:
            n_points = self.M if self.quadrature == 'trapezoid' else TRAJECTORY_POINTS
        n_points = int(n_points)
        s = np.linspace(0.0, 1.0, n_points)
        z = np.asarray(z, dtype=float)
        q, qd, qdd = self._plan_states(np.asarray(x0, dtype=float), z, s)
        tf = float(np.exp(z[-1]))
        u = np.asarray(self.arm.f_id_map(n_points)(q.T, qd.T, qdd.T)).T
        u = u.reshape(n_points, self.nq)
        return {'t': s * tf, 'q': q, 'qd': qd, 'qdd': qdd, 'u': u, 'tf': tf}

    def solution(self, x0, target, w_p, w_v, z, success=True, message='', solve_ms=0.0,
                 iterations=0, kkt=float('nan'), starts=1):
        """
        Build the :class:`ForwardSolution` of a decision vector.

        Parameters
        ----------
        x0, target, w_p, w_v
            Problem data as in :meth:`solve`.
        z : array_like
            (nz,) decision vector.
        success, message, solve_ms, iterations, kkt, starts
            Solver report.

        Returns
        -------
        ForwardSolution
            Grid trajectory, hand path, cost and its named terms.

        """
        x0 = np.asarray(x0, dtype=float)
        target = np.asarray(target, dtype=float)
        z = np.asarray(z, dtype=float)
        traj = self.trajectory(x0, z)
        hand = self.arm.fk(traj['q'])
        hand_vel = self.arm.hand_velocity(traj['q'], traj['qd'])
        cost_fn = self.cost_cls(w_p=float(w_p), w_v=float(w_v))
        x_f = np.concatenate([traj['q'][-1], traj['qd'][-1]])
        if self.quadrature == 'gauss':   # the problem's own quadrature, not the grid's
            values = self.f_terms(z, self.params_vector(x0, target, w_p, w_v))
            names = ('position', 'velocity', 'energy')
            terms = {name: float(v) for name, v in zip(names, values)}
        else:
            terms = cost_fn.terms(self.arm, x_f, target, traj['u'], traj['tf'])
        cost = float(sum(terms.values()))
        finite = bool(np.isfinite(cost) and np.all(np.isfinite(traj['u'])))
        if success and not finite:
            success, message = False, 'non-finite solution'
        return ForwardSolution(
            t=traj['t'], q=traj['q'], qd=traj['qd'], qdd=traj['qdd'], u=traj['u'], hand=hand,
            tf=traj['tf'], cost=cost, cost_terms=terms, success=bool(success),
            message=message, solve_ms=float(solve_ms), z=z.copy(), hand_velocity=hand_vel,
            x0=x0.copy(), target=target.copy(), action=self.action, w_p=float(w_p),
            w_v=float(w_v), iterations=int(iterations), kkt_error=float(kkt), method='cubic',
            starts=int(starts))
