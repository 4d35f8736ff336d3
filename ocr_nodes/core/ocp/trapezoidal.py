"""
The full trapezoidal transcription of eqs. (2.3)-(2.4), solved by IPOPT.

NLP variables (x_1..x_M, u_1..u_M, tf), trapezoidal defects as equality constraints.
Without a tight bound on tf it tends to slow, pendulum-like motions in which gravity does
the work (tf at its upper bound, small torques) -- solutions of the discretised problem
that have little to do with reaching; it is useful as a check of the cubic solutions
(started from them), for the thesis's KKT estimator of ch. 3 (whose conditions are this
transcription's) and for benchmarks.
"""
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.ocp.costs import cost_class, ParameterLayout, trapezoid_weights
from ocr_nodes.core.ocp.cubic import DEFAULT_TF_BOUNDS
from ocr_nodes.core.ocp.solution import ForwardSolution
from ocr_nodes.core.ocp.starts import DEFAULT_TF_GUESS


class TrapezoidalOCP:
    """
    Full transcription of eqs. (2.3)-(2.4) solved with IPOPT.

    NLP variables w = (x_1..x_M (2 nq x M), u_1..u_M (nq x M), tf); constraints
    x_1 = x0 and the trapezoidal defects
    x_k - x_{k-1} - Delta/2 (f(x_k, u_k) + f(x_{k-1}, u_{k-1})) = 0, k = 2..M (eq. (2.4)),
    with f the forward dynamics of the arm (``f_xdot``) and Delta = tf/(M-1).

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model.
    action : str
        'reach' or 'punch'.
    M : int
        Number of grid points.
    tf_max : float
        Upper bound on tf, s (the lower bound is ``tf_min``).
    tf_min : float
        Lower bound on tf, s.
    q_bound, qd_bound, u_bound : float
        Loose symmetric bounds |q| <= q_bound (rad, about q0), |qd| <= qd_bound (rad/s),
        |u| <= u_bound (N m), as in sec. 2.1.1.
    ipopt_options : dict, optional
        Extra IPOPT options.

    """

    def __init__(self, arm, action='reach', M=THESIS_GRID_POINTS, tf_max=DEFAULT_TF_BOUNDS[1],
                 tf_min=DEFAULT_TF_BOUNDS[0], q_bound=2 * np.pi, qd_bound=50.0,
                 u_bound=500.0, ipopt_options=None):
        self.arm = arm
        self.action = action
        self.cost_cls = cost_class(action)
        self.M = int(M)
        self.nq = int(arm.nq)
        self.nx = 2 * self.nq
        self.nc = int(arm.f_fk.size1_out(0))
        self.layout = ParameterLayout(self.nq, self.nc)
        self.tf_bounds = (float(tf_min), float(tf_max))
        self.bounds = (float(q_bound), float(qd_bound), float(u_bound))
        self._build(ipopt_options or {})

    def _build(self, extra):
        nq, nx, M = self.nq, self.nx, self.M
        X = ca.MX.sym('X', nx, M)
        U = ca.MX.sym('U', nq, M)
        tf = ca.MX.sym('tf')
        p = ca.MX.sym('p', self.layout.size)
        x0, target, w_p, w_v = self.layout.split(p)
        delta = tf / (M - 1)
        xdot = self.arm.f_xdot.map(M)(X, U)
        defects = X[:, 1:] - X[:, :-1] - delta / 2 * (xdot[:, 1:] + xdot[:, :-1])
        phi = self.cost_cls.features(self.arm, X[:, -1], target)
        c = ca.DM(trapezoid_weights(M)).T
        energy = delta / 2 * ca.sum2(c * ca.sum1(U ** 2))
        objective = w_p * phi[0] + w_v * phi[1] + energy
        w = ca.vertcat(ca.vec(X), ca.vec(U), tf)
        g = ca.vertcat(X[:, 0] - x0, ca.vec(defects))
        opts = {'print_time': False, 'ipopt.print_level': 0, 'ipopt.sb': 'yes',
                'ipopt.max_iter': 3000, 'ipopt.tol': 1e-8}
        opts.update(extra)
        problem = {'x': w, 'p': p, 'f': objective, 'g': g}
        self.solver = ca.nlpsol('trapezoidal', 'ipopt', problem, opts)
        self.f_defects = ca.Function('defects', [w, p], [g])
        self.n_w = w.shape[0]
        self.n_g = g.shape[0]

    def _bounds(self, x0):
        q_b, qd_b, u_b = self.bounds
        nq, M = self.nq, self.M
        xlo = np.concatenate([x0[:nq] - q_b, -qd_b * np.ones(nq)])
        xhi = np.concatenate([x0[:nq] + q_b, qd_b * np.ones(nq)])
        lbw = np.concatenate([np.tile(xlo, M), -u_b * np.ones(nq * M), [self.tf_bounds[0]]])
        ubw = np.concatenate([np.tile(xhi, M), u_b * np.ones(nq * M), [self.tf_bounds[1]]])
        return lbw, ubw

    def pack(self, q, qd, u, tf):
        """Pack (M, nq) arrays and tf into the NLP vector (e.g. a cubic solution)."""
        X = np.concatenate([q, qd], axis=1).T
        return np.concatenate([X.ravel(order='F'), np.asarray(u).T.ravel(order='F'), [tf]])

    def unpack(self, w):
        """Split an NLP vector into X (M, 2 nq), U (M, nq) and tf."""
        w = np.asarray(w, dtype=float).ravel()
        nx, nq, M = self.nx, self.nq, self.M
        X = w[:nx * M].reshape(M, nx)
        U = w[nx * M:nx * M + nq * M].reshape(M, nq)
        return X, U, float(w[-1])

    def defects(self, w, x0, target, w_p, w_v):
        """Constraint values (x_1 - x0 and the defects of eq. (2.4)), (n_g,)."""
        p = self.layout.rows(np.ravel(x0)[None], np.ravel(target)[None], [w_p], [w_v])[0]
        return np.asarray(self.f_defects(w, p)).ravel()

    def solve(self, x0, target, w_p, w_v, warm=None):
        """
        Solve the transcribed problem with IPOPT.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state.
        target : array_like
            Target c.
        w_p, w_v : float
            Weights.
        warm : ForwardSolution or array_like, optional
            Initial guess: a solution (e.g. the cubic one) or an NLP vector; default the
            resting start state with zero torques and tf = 0.8 s.

        Returns
        -------
        ForwardSolution
            ``success`` from IPOPT's return status; ``z`` is the NLP vector.

        """
        t_start = time.perf_counter()
        x0 = np.asarray(x0, dtype=float).ravel()
        target = np.asarray(target, dtype=float).ravel()
        p = self.layout.rows(x0[None], target[None], [w_p], [w_v])[0]
        if isinstance(warm, ForwardSolution):
            w0 = self.pack(warm.q, warm.qd, warm.u, warm.tf)
        elif warm is not None:
            w0 = np.asarray(warm, dtype=float).ravel()
        else:
            X0 = np.tile(x0, (self.M, 1))
            U0 = np.asarray(self.arm.f_id_map(self.M)(
                X0[:, :self.nq].T, X0[:, self.nq:].T, np.zeros((self.nq, self.M)))).T
            w0 = self.pack(X0[:, :self.nq], X0[:, self.nq:], U0, DEFAULT_TF_GUESS)
        lbw, ubw = self._bounds(x0)
        w0 = np.clip(w0, lbw, ubw)
        res = self.solver(x0=w0, p=p, lbx=lbw, ubx=ubw, lbg=0.0, ubg=0.0)
        stats = self.solver.stats()
        w = np.asarray(res['x']).ravel()
        X, U, tf = self.unpack(w)
        q, qd = X[:, :self.nq], X[:, self.nq:]
        qdd = np.asarray(self.arm.f_fd_map(self.M)(q.T, qd.T, U.T)).T
        hand = self.arm.fk(q)
        hand_vel = self.arm.hand_velocity(q, qd)
        cost_fn = self.cost_cls(w_p=float(w_p), w_v=float(w_v))
        terms = cost_fn.terms(self.arm, X[-1], target, U, tf)
        iters = stats.get('iter_count', 0)
        it_stats = stats.get('iterations', {}) or {}
        inf_du = it_stats.get('inf_du', [float('nan')])
        return ForwardSolution(
            t=np.linspace(0.0, tf, self.M), q=q, qd=qd, qdd=qdd, u=U, hand=hand, tf=tf,
            cost=float(res['f']), cost_terms=terms, success=bool(stats.get('success', False)),
            message=str(stats.get('return_status', '')),
            solve_ms=1e3 * (time.perf_counter() - t_start), z=w, hand_velocity=hand_vel,
            x0=x0, target=target, action=self.action, w_p=float(w_p), w_v=float(w_v),
            iterations=int(iters), kkt_error=float(inf_du[-1]) if len(inf_du) else np.nan,
            method='trapezoidal')
