"""
Maximum-likelihood weights: the forward-optimal trajectory that fits the tracked arm best (ch. 3).

:class:`MLRefinement` solves

    min_{theta, q0, qd0}  1/2 sum_t sum_s L_s^2 |n_s(q(t)) - n_obs_s(t)|^2,
    q(t) = cubic (q0, qd0, z*),  z* = the forward solution for psi = exp(theta)
    from the start state (q0, qd0) (sec. 2.1.1, :class:`ocr_nodes.core.ocp.cubic.CubicOCP`),

i.e. the weight pair psi = (w_p, w_v) of eq. (2.7)/(3.11) or (2.8)/(3.12) (and the start
state) whose optimal trajectory explains the observed segment directions n_obs_s of the
upper arm and forearm (lengths L_s) best; tracker noise enters through positions only, so
this is the maximum-likelihood estimate under isotropic position noise.

The forward solutions are warm-started Newton solves of the project's forward solver; their
sensitivities follow from the implicit-function theorem on the forward problem with its
active bounds held (:meth:`MLRefinement.outer_jacobian`; without active bounds dz*/dp =
-H_zz^-1 d(grad_z J)/dp, J the Lagrangian of
:meth:`ocr_nodes.core.ioc.cubic.CubicIOC.evaluate`), so the outer problem is a 2 + 2 nq
parameter Levenberg-Marquardt fit over p = (theta, q0, qd0). It
starts from the linear ('cubic') estimate; for data on the optimal family that is already
the solution. The optimal cubic cannot fit better than the unconstrained cubic of the
directions: when the solution misfits clearly more (20 %), the misfit is scanned on a coarse
weight grid (forward solves warm-started along the grid) and the local fit restarted from
the best grid point; the better of the two is kept. Optionally (``global_check``) the
estimate is checked against the forward model's own multi-start solution at its weights,
and refitted from a grid of cold-started forward solutions when it is only a local optimum.

The model chooses its own t_f (the weights set the duration); observed frames after it are
compared with the posture where the plan ends. Its onset is fitted too (delta, within
``ONSET_SHIFT_S`` of the segment's first frame; frames before it see the start posture): the
onset found on the hand speed is uncertain by a frame or two, and a plan held to start at
the wrong frame biases w_v by a decade. A weight is called identifiable only if, beyond the
local standard error, the misfit rises by ``PROFILE_CHI2`` with the weight moved
``PROFILE_DELTA_LOG10`` either way and the rest refitted (:meth:`MLRefinement.profile`).

One :class:`MLRefinement` is one refinement: it holds the data, the budget of forward solves
(a count, so that the same input gives the same estimate anywhere) and the counters; the
forward solvers themselves are built once per estimator (:meth:`CubicIOC.forward_solver`,
:meth:`CubicIOC.coarse_solver`).
"""
import math

import numpy as np
from ocr_nodes.core.ioc.cubic_fit import direction_function, direction_residuals
from ocr_nodes.core.ioc.diagnostics import cartesian_target
from ocr_nodes.core.ioc.direction_residual import DirectionResidual
from ocr_nodes.core.ocp.cubic import cubic_coefficients
from ocr_nodes.core.ocp.solution import CubicFit

#: a direction misfit (RMS, m) this small is the rounding of noise-free data: converged
ROUNDING_MISFIT_M = 1e-9
#: how far the plan's onset may lie from the segment's first frame, s. The onset on the
#: hand speed is uncertain by a frame or two on the model's own motion (a plan held to start
#: at a frame where the arm still rests, or already moves, biases w_v by a decade and more,
#: noise-free); on people it comes earlier than the plan's: their speed rises slowly from
#: rest where the plan's cubics start with their full acceleration (0.1 s bound 23 of the
#: 30 real fits, 0.2 s 13, 0.3 s 3; the simulated calibration is the same at 0.1 and 0.3)
ONSET_SHIFT_S = 0.3
#: the likelihood-ratio check of :meth:`MLRefinement.profile`: each log10 weight moved by
#: this much either way (twice ``diagnostics.SE_LOG10_MAX``, the local test's 2 sigma), the
#: rest refitted with at most ``PROFILE_SOLVES`` forward solves; the weight is determined
#: when the misfit rises by at least ``PROFILE_CHI2`` (chi-square units) on both sides
PROFILE_DELTA_LOG10 = 0.5
PROFILE_SOLVES = 15
PROFILE_CHI2 = 4.0


def _bound_side(value, lo, hi):
    """Return 'lower' / 'upper' when ``value`` sits at that end of [lo, hi], else ''."""
    return 'lower' if value <= lo + 1e-9 else ('upper' if value >= hi - 1e-9 else '')


class MLRefinement:
    """
    One maximum-likelihood refinement of the weights of a tracked segment.

    Parameters
    ----------
    ioc : CubicIOC
        The estimator: arm, Lagrangian derivatives and forward solvers.
    t : array_like
        (T,) frame times from the segment start, s.
    dirs : list of tuple
        Observed segment directions, as for
        :func:`ocr_nodes.core.ioc.cubic_fit.fit_cubic_directions`.
    fit : CubicFit
        The unconstrained cubic fit of the directions (start point, misfit floor).
    target : array_like
        Target hand position.
    max_iter : int
        Outer iterations per start.
    log10_bounds : tuple of float
        Box for log10 w; a weight at the upper bound is reported as such (the trajectory
        no longer changes with it: e.g. any large w_v stops the hand).
    tol : float, optional
        Relative decrease of the misfit (sum of squares) at which to stop. Default: the
        decrease worth 1 % of one residual variance, 0.01 / (n - p) for n residuals and
        p = 2 + 2 nq parameters (Delta chi^2 < 0.01: the estimate moves by ~0.1 of its
        standard error at most), which also holds for noise-free data, where the
        misfit falls by orders of magnitude per iteration until it reaches rounding.
    max_solves : int
        Budget of forward solves (an iteration count, never a clock: the same input gives
        the same estimate on any machine and under any load).
    grid_log10 : tuple of sequence
        log10 w_p and log10 w_v values of the coarse scan.
    global_check : bool
        Also solve the forward problem at the estimate from scratch (multi-start): the
        fitted trajectory is only a local optimum for the estimated weights when the
        global one costs less (the weights then do not explain the motion as the forward
        model would produce it). The fit is then restarted from the best point of the
        weight grid scanned with cold-started forward solves (the model's own
        predictions) and the restart's result is kept when it passes the same check;
        ``info['globally_optimal']`` reports the check of the returned estimate.
    onset_bounds : tuple of float
        Range of the plan's onset after the segment's first frame, s (a free parameter of
        the fit, as t_f is); (0, 0) holds the onset at the segment's start.

    """

    def __init__(self, ioc, t, dirs, fit, target, max_iter=30, log10_bounds=(-3.0, 6.0),
                 tol=None, max_solves=120,
                 grid_log10=((0.0, 1.0, 2.0, 3.0, 4.0), (0.0, 1.5, 3.0)), global_check=False,
                 onset_bounds=(-ONSET_SHIFT_S, ONSET_SHIFT_S)):
        self.ioc = ioc
        self.nq = ioc.arm.nq
        self.target = cartesian_target(ioc.arm, target)
        self.ocp = ioc.forward_solver()
        self.coarse = ioc.coarse_solver()
        self.dfun = direction_function(self.nq)
        self.t = np.asarray(t, dtype=float)
        self.dirs = dirs
        #: per segment: the frames where it was tracked, its observed directions there, its
        #: length, whether it is the upper arm, and its rows in the stacked residual
        self._segments = []
        row = 0
        for n_obs, length, which in dirs:
            ok = np.flatnonzero(np.all(np.isfinite(n_obs), axis=1))
            rows = slice(row, row + ok.size * n_obs.shape[1])
            row = rows.stop
            n_ok = n_obs[ok]
            if ok.size == n_obs.shape[0]:
                ok = slice(None)    # tracked throughout: views instead of copies
            self._segments.append((ok, n_ok, length, which == 'upper', rows))
        self._n_residuals = row
        self._compiled_residual = DirectionResidual(
            self.nq, self.t, [(ok, n_ok, length, upper) for ok, n_ok, length, upper, _
                              in self._segments])
        self.fit = fit
        self.max_iter = max_iter
        self.tol = tol
        self.max_solves = max_solves
        self.grid_log10 = grid_log10
        self.global_check = global_check
        self.lo, self.hi = (math.log(10.0) * b for b in log10_bounds)
        self.onset_bounds = (float(onset_bounds[0]), float(onset_bounds[1]))
        self.free_onset = self.onset_bounds[0] < self.onset_bounds[1]
        #: parameters of the fit: theta (2), q0, qd0 (nq each) and, when free, the onset
        self.n_params = 2 + 2 * self.nq + (1 if self.free_onset else 0)
        #: forward solves so far
        self.solves = 0
        #: budget: the solve count at which forward solves stop
        self.solve_limit = max_solves

    # ------------------------------------------------------------------ forward problem
    def exhausted(self):
        """Whether the budget of forward solves is spent."""
        return self.solves >= self.solve_limit

    def _to_solver_z(self, q0, qd0, z):
        """(b2, b3, t_f) -> the solver's endpoint form (q_f, qd_f, log t_f)."""
        nq = self.nq
        b2, b3, tf = z[:nq], z[nq:2 * nq], z[2 * nq]
        return np.concatenate([q0 + qd0 * tf + b2 + b3, qd0 + (2.0 * b2 + 3.0 * b3) / tf,
                               [math.log(tf)]])

    def _from_solver_z(self, q0, qd0, zs):
        """(q_f, qd_f, log t_f), the solver's endpoint form -> (b2, b3, t_f)."""
        _, v0, b2, b3, tf = cubic_coefficients(np.concatenate([q0, qd0]), zs, self.nq)
        return np.concatenate([b2, b3, [float(tf)]])

    def cold_solve(self, x0, w_p, w_v):
        """
        Multi-start forward solve, its starts run on a coarse grid, polished on the fine one.

        The solver's starting guesses are solved on the 21-point grid of
        :meth:`CubicIOC.coarse_solver` (a fifth of the work; the competing local optima of
        the punch are the same there), the best converged one is then solved warm on the
        estimator's grid.

        Parameters
        ----------
        x0 : numpy.ndarray
            (2 nq,) start state.
        w_p, w_v : float
            Weights.

        Returns
        -------
        tuple
            (z in the solver's form, J, success).

        """
        z, _, ok = self.coarse.solve_z(x0, self.target, w_p, w_v)[:3]
        if not ok:
            return z, math.nan, False
        return self.ocp.solve_z(x0, self.target, w_p, w_v, warm=z)[:3]

    def duration_from(self, x0, psi, fit):
        """
        Duration of the forward model's optimal plan from a start state, at weights psi.

        Solved warm from the end state and duration of ``fit`` (a fitted plan: its endpoint
        form does not depend on the start), cold (:meth:`cold_solve`) when that fails; not
        counted against the budget.

        Parameters
        ----------
        x0 : numpy.ndarray
            (2 nq,) start state.
        psi : numpy.ndarray
            (2,) weights.
        fit : CubicFit
            A plan of this refinement's family (``q0``, ``qd0``, ``z`` = (b2, b3, t_f)).

        Returns
        -------
        float or None
            t_f (s), None when no solve converged.

        """
        try:
            warm = self._to_solver_z(fit.q0, fit.qd0, fit.z)
            zs, _, ok = self.ocp.solve_z(x0, self.target, psi[0], psi[1], warm=warm)[:3]
            if not ok:
                zs, _, ok = self.cold_solve(x0, psi[0], psi[1])
        except (ValueError, FloatingPointError):
            return None
        return float(np.exp(zs[-1])) if ok else None

    def forward(self, q0, qd0, z_guess, theta):
        """
        Forward solution from a start state at weights exp(theta), or None.

        Counts against the budget (None once it is spent). Solved warm from ``z_guess``
        when it is given and finite, else by :meth:`cold_solve`.

        Parameters
        ----------
        q0, qd0 : numpy.ndarray
            (nq,) start state.
        z_guess : numpy.ndarray or None
            (2 nq + 1,) (b2, b3, t_f) to start from.
        theta : numpy.ndarray
            (2,) log weights.

        Returns
        -------
        numpy.ndarray or None
            (2 nq + 1,) (b2, b3, t_f) of the solution; None when the solve failed.

        """
        if self.exhausted():
            return None
        self.solves += 1
        x0 = np.concatenate([q0, qd0])
        psi = np.exp(theta)
        try:
            warm = None if z_guess is None else self._to_solver_z(q0, qd0, z_guess)
            if warm is not None and np.all(np.isfinite(warm)):
                zs, _, success = self.ocp.solve_z(x0, self.target, psi[0], psi[1],
                                                  warm=warm)[:3]
            else:
                zs, _, success = self.cold_solve(x0, psi[0], psi[1])
        except (ValueError, FloatingPointError):
            return None
        if not success:
            return None
        return self._from_solver_z(q0, qd0, np.asarray(zs, dtype=float))

    def derivatives(self, q0, qd0, z, theta):
        """Lagrangian derivatives at a forward solution (:meth:`CubicIOC.evaluate`)."""
        return self.ioc.evaluate(q0, qd0, z, np.exp(theta), self.target)

    # ------------------------------------------------------------------ direction misfit
    def residual(self, q0, qd0, z, delta=0.0, jac=True):
        """
        Direction misfit L_s (n_s(q(t)) - n_obs_s(t)) of a cubic and its Jacobian.

        The plan starts ``delta`` s after the segment's first frame (the onset found on the
        hand speed is uncertain by a frame or two, and the fit of a plan that must start
        moving at the wrong frame is biased: :meth:`levenberg_marquardt` frees it); frames
        before it see the arm at the start posture, frames after its t_f where it ends.

        Parameters
        ----------
        q0, qd0 : numpy.ndarray
            (nq,) start state.
        z : numpy.ndarray
            (2 nq + 1,) (b2, b3, t_f).
        delta : float
            Onset of the plan after the segment's start, s.
        jac : bool
            Also return the Jacobian.

        Returns
        -------
        r : numpy.ndarray
            Stacked residuals of the observed frames, m.
        jacobian : numpy.ndarray or None
            d r / d (q0, qd0, b2, b3, t_f, delta), (len(r), 4 nq + 2).

        """
        if self._compiled_residual.compiled:
            return self._compiled_residual(q0, qd0, z, delta, jac)
        return self.residual_numpy(q0, qd0, z, delta, jac)

    def residual_numpy(self, q0, qd0, z, delta=0.0, jac=True):
        """:meth:`residual` in numpy (the reference of the compiled one, and its fallback)."""
        t, nq = self.t, self.nq
        tf = z[-1]
        tau = t - delta
        # frames after the planned t_f see the arm where the plan ends (the segment's end
        # is found on the hand speed, the model chooses its own t_f), frames before its
        # onset the start posture
        late, early = tau > tf, tau < 0.0
        tc = np.where(late, tf, np.where(early, 0.0, tau))
        s = tc / tf
        s2, s3 = s[:, None] ** 2, s[:, None] ** 3
        b2, b3 = z[:nq], z[nq:2 * nq]
        q = q0 + qd0 * tc[:, None] + b2 * s2 + b3 * s3
        n_u, n_f, dn_u, dn_f = self.dfun(q, derivatives=jac)
        r = np.empty(self._n_residuals)
        nc = 4 * nq + 2
        jacobian = np.empty((self._n_residuals, nc)) if jac else None
        if jac:
            factors = np.stack([np.ones_like(t), tc, s2[:, 0], s3[:, 0]], axis=1)
            # d q(t_c) / d t_f: through s = t / t_f before t_f, through t_c = t_f after it
            dq_dtf = np.where(late[:, None], qd0[None, :],
                              np.where(early[:, None], 0.0,
                                       -(2.0 * b2 * s2 + 3.0 * b3 * s3) / tf))
            # d q / d delta = -qd(t - delta) while the plan runs
            dq_dd = np.where((late | early)[:, None], 0.0,
                             -(qd0 + (2.0 * b2 * s[:, None] + 3.0 * b3 * s2) / tf))
        for ok, n_obs, length, upper, rows in self._segments:
            model, dmod = (n_u, dn_u) if upper else (n_f, dn_f)
            r[rows] = (length * (model[ok] - n_obs)).ravel()
            if jac:    # columns: q0, qd0, b2, b3 (nq each), tf, delta
                dm = length * dmod[ok]                                      # (T, d, nq)
                out = jacobian[rows].reshape(dm.shape[0], dm.shape[1], nc)
                out[:, :, :4 * nq] = (dm[:, :, None, :] * factors[ok][:, None, :, None]
                                      ).reshape(dm.shape[0], dm.shape[1], 4 * nq)
                out[:, :, 4 * nq] = np.einsum('tdj,tj->td', dm, dq_dtf[ok])
                out[:, :, 4 * nq + 1] = np.einsum('tdj,tj->td', dm, dq_dd[ok])
        return r, jacobian

    def outer_jacobian(self, ev, theta, jr, q0, qd0, z):
        """
        Jacobian of the misfit with respect to p = (theta, q0, qd0, delta) through z*(p).

        The implicit-function theorem on the forward solver's own problem: its variables
        v = (q_f, qd_f, log t_f) (the endpoint form of z), its box on v and its path bounds
        at the interior nodes (:meth:`active_constraints`). With the active constraints
        c_a >= 0 (gradients A = dc/dv, multipliers mu >= 0 from grad_v J = A^T mu) the
        solution moves as

            [H - sum mu_a hess c_a, -A^T] [dv ]   [-d(grad_v J - A^T mu)/dp]
            [A,                      0  ] [dmu] = [-dc/dp                  ] dp,

        H the Hessian of the Lagrangian J of :meth:`ocr_nodes.core.ioc.cubic.CubicIOC.evaluate`
        in v (the chain rule through z(v), with its curvature against grad_z J, which is
        not zero at a bound). Without active constraints this is -H_zz^-1 d(grad_z J)/dp;
        with them (every optimal punch ends with its joint velocities at qd_max) the fit's
        steps follow the solutions along their bounds.

        Parameters
        ----------
        ev : dict
            :meth:`derivatives` at the forward solution.
        theta : numpy.ndarray
            (2,) log weights.
        jr : numpy.ndarray
            Jacobian of :meth:`residual` at the forward solution.
        q0, qd0, z : numpy.ndarray
            The start state and the solution (b2, b3, t_f).

        Returns
        -------
        jp : numpy.ndarray
            (len(r), 3 + 2 nq) d r / d p.
        dz_dp : numpy.ndarray
            (2 nq + 1, 2 + 2 nq) sensitivities of (b2, b3, t_f) to (theta, q0, qd0) (the
            onset delta does not change the plan).

        Raises
        ------
        numpy.linalg.LinAlgError
            When the system is singular.

        """
        nq = self.nq
        nx = 2 * nq
        zs = self._to_solver_z(q0, qd0, z)
        v = np.r_[q0, qd0, zs]
        d_w, curv = self.ioc.endpoint(v, ev['grad'][nx:])
        hess_v = d_w.T @ ev['hess'] @ d_w + curv
        dz_dzs = d_w[nx:, nx:]
        grad_zs = dz_dzs.T @ ev['grad'][nx:]
        rows, curvature = self.active_constraints(v)
        n_a = rows.shape[0]
        if n_a:
            from scipy.optimize import nnls
            mu = nnls(rows[:, nx:].T, grad_zs)[0]
            keep = mu > 1e-10 * max(float(np.max(mu)), 1e-300)
            rows, mu = rows[keep], mu[keep]
            curvature = [c for c, k in zip(curvature, keep) if k]
            for m_a, hess_c in zip(mu, curvature):
                if hess_c is not None:
                    hess_v = hess_v - m_a * hess_c
            n_a = rows.shape[0]
        nz = zs.size
        kkt = np.zeros((nz + n_a, nz + n_a))
        kkt[:nz, :nz] = hess_v[nx:, nx:]
        kkt[:nz, nz:] = -rows[:, nx:].T
        kkt[nz:, :nz] = rows[:, nx:]
        rhs = np.zeros((nz + n_a, 2 + nx))
        rhs[:nz, :2] = dz_dzs.T @ ev['G'] * np.exp(theta)[None, :]
        rhs[:nz, 2:] = hess_v[nx:, :nx]
        rhs[nz:, 2:] = rows[:, :nx]
        dzs_dp = -np.linalg.solve(kkt, rhs)[:nz]
        dz_dp = dz_dzs @ dzs_dp
        dz_dp[:, 2:] += d_w[nx:, :nx]
        jp = np.empty((jr.shape[0], 3 + 2 * nq))
        jp[:, :2 + 2 * nq] = jr[:, 2 * nq:4 * nq + 1] @ dz_dp
        jp[:, 2:2 + 2 * nq] += jr[:, :2 * nq]
        jp[:, -1] = jr[:, -1]    # the onset moves the plan in time, not the plan
        return jp, dz_dp

    def active_constraints(self, v, tol=1e-4):
        """
        Return the forward solver's constraints c >= 0 that hold with equality at a solution.

        Parameters
        ----------
        v : numpy.ndarray
            (4 nq + 1,) (q0, qd0, q_f, qd_f, log t_f).
        tol : float
            A constraint counts as active below this value (rad, rad/s, log s; the
            solver meets its path bounds to 1e-5).

        Returns
        -------
        rows : numpy.ndarray
            (n, 4 nq + 1) their gradients dc/dv.
        curvature : list
            Per constraint None (linear in v) or hess_v c.

        """
        nq, nx = self.nq, 2 * self.nq
        ocp = self.ocp
        x0, zs = v[:nx], v[nx:]
        rows, curvature = [], []
        for i in np.flatnonzero(zs - ocp.z_lower <= tol):
            rows.append(np.eye(v.size)[nx + i])
            curvature.append(None)
        for i in np.flatnonzero(ocp.z_upper - zs <= tol):
            rows.append(-np.eye(v.size)[nx + i])
            curvature.append(None)
        # (4, K, nq): q - lo, hi - q, vmax - qd, vmax + qd at the path nodes
        margins = ocp.path.constraints(zs, x0, *ocp.path_bounds_for(x0))
        signs = (1.0, -1.0, -1.0, 1.0)
        offsets = (0, 0, nq, nq)
        for kind, (sign, off) in enumerate(zip(signs, offsets)):
            for j, k in zip(*np.nonzero(margins[kind].T <= tol)):     # by joint, then node
                s_k = float(ocp.path.s[k])
                weight = np.zeros(nx)
                weight[off + j] = sign
                _, jac, hess = self.ioc.path_state(v, s_k, weight)
                rows.append(sign * jac[off + j])
                curvature.append(hess)
        if not rows:
            return np.zeros((0, v.size)), []
        return np.stack(rows), curvature

    def misfit_floor(self):
        """RMS direction misfit of the unconstrained cubic ``fit``, m."""
        fit, nq = self.fit, self.nq
        vand = np.vander(self.t / fit.tf, 4, increasing=True)
        coef = np.stack([fit.q0, fit.qd0 * fit.tf, fit.z[:nq], fit.z[nq:2 * nq]])
        return float(np.sqrt(np.mean(direction_residuals(vand, coef, self.dirs, self.dfun,
                                                         jac=False)[0] ** 2)))

    def still_misfit(self):
        """
        RMS direction misfit of a still arm (each segment at its mean direction), m.

        The scale of the observed motion: the relative residual of a fit is its misfit
        over this one (0 = every frame explained, 1 = no better than not moving).
        """
        res = []
        for _, n_ok, length, _, _ in self._segments:
            mean = np.mean(n_ok, axis=0)
            mean = mean / max(float(np.linalg.norm(mean)), 1e-12)
            res.append((length * (n_ok - mean)).ravel())
        r = np.concatenate(res)
        return float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0

    # ------------------------------------------------------------------ the fit
    def levenberg_marquardt(self, theta, z_guess, share=None, state=None, fixed=None,
                            stop_below=-1.0):
        """
        Local fit of (theta, q0, qd0, delta) from a start (``fit``'s start state by default).

        Parameters
        ----------
        theta : numpy.ndarray
            (2,) starting log weights.
        z_guess : numpy.ndarray or None
            (b2, b3, t_f) to warm-start the first forward solve from (None: cold).
        share : int, optional
            Forward solves this run may use (default: up to the budget).
        state : tuple, optional
            (q0, qd0) or (q0, qd0, delta) to start from (default ``fit``'s, delta 0).
        fixed : int, optional
            A log weight (0: w_p, 1: w_v) held at its start value (:meth:`profile`).
        stop_below : float
            Stop once the sum of squares falls below this (:meth:`profile`: the answer is
            known then).

        Returns
        -------
        dict or None
            'q0', 'qd0', 'delta' (the plan's onset, s), 'z', 'theta', 'misfit' (RMS, m),
            'iterations', 'converged', 'jacobian' (d r / d p), 'residual'; None when no
            forward solve converged.

        """
        nq, n_p = self.nq, self.n_params
        limit = self.solve_limit if share is None else self.solves + share
        state = (self.fit.q0, self.fit.qd0) if state is None else state
        q0, qd0 = np.array(state[0], dtype=float), np.array(state[1], dtype=float)
        z = self.forward(q0, qd0, z_guess, theta)
        if z is None and z_guess is not None:
            z = self.forward(q0, qd0, None, theta)
        if z is None:
            return None
        delta = float(state[2]) if len(state) > 2 else self.best_onset(q0, qd0, z)
        ev = self.derivatives(q0, qd0, z, theta)
        r, jr = self.residual(q0, qd0, z, delta)
        cost = float(r @ r)
        mu, it, converged = 1e-3, 0, False
        rel_tol = (0.01 / max(r.size - 2 - 2 * nq, 1)) if self.tol is None else float(self.tol)
        free = np.arange(n_p) != (-1 if fixed is None else fixed)
        for it in range(1, self.max_iter + 1):
            if cost < stop_below:
                break
            try:
                jp, dz_dp = self.outer_jacobian(ev, theta, jr, q0, qd0, z)
            except np.linalg.LinAlgError:
                break
            jp = np.ascontiguousarray(jp[:, :n_p])
            jtj = jp.T @ jp
            grad_p = jp.T @ r
            dscale = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))),
                                                          1e-300))
            accepted, solved = False, 0
            while not self.exhausted() and self.solves < limit and mu <= 1e8:
                step = np.zeros(n_p)
                step[free] = -np.linalg.solve(
                    jtj[np.ix_(free, free)] + mu * np.diag(dscale[free]), grad_p[free])
                th_t = np.clip(theta + step[:2], self.lo, self.hi)
                p_step = np.concatenate([th_t - theta, step[2:2 + 2 * nq]])
                q0_t, qd0_t = q0 + step[2:2 + nq], qd0 + step[2 + nq:2 + 2 * nq]
                d_t = (float(np.clip(delta + step[-1], *self.onset_bounds))
                       if self.free_onset else delta)
                z_try = z + dz_dp @ p_step
                if not z_try[-1] > 0.05 * z[-1]:
                    z_try = z.copy()
                z_t = self.forward(q0_t, qd0_t, z_try, th_t)
                if z_t is not None:
                    solved += 1
                    r_t, _ = self.residual(q0_t, qd0_t, z_t, d_t, jac=False)
                    cost_t = float(r_t @ r_t)
                    if cost_t < cost:
                        accepted = True
                        break
                mu *= 10.0
            if not accepted:
                # no step lowers the misfit: a minimum, unless the forward solves of the
                # trial steps failed (then nothing was learnt) or the budget ended it
                converged = mu > 1e8 and solved > 0
                break
            rel = (cost - cost_t) / max(cost, 1e-300)
            theta, q0, qd0, delta = th_t, q0_t, qd0_t, d_t
            z = z_t
            ev = self.derivatives(q0, qd0, z, theta)
            r, jr = self.residual(q0, qd0, z, delta)
            cost = cost_t
            mu = max(mu / 10.0, 1e-9)
            if rel < rel_tol or cost < 1e-24:
                converged = True
                break
        misfit = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
        # explained to the rounding of the data: no step can lower the misfit any more,
        # whatever the damping says
        converged = converged or misfit <= ROUNDING_MISFIT_M
        try:
            jp = np.ascontiguousarray(self.outer_jacobian(ev, theta, jr, q0, qd0, z)[0][:, :n_p])
        except np.linalg.LinAlgError:
            jp = np.full((r.size, n_p), np.nan)
        return {'q0': q0, 'qd0': qd0, 'delta': delta, 'z': z, 'theta': theta,
                'misfit': misfit, 'iterations': it, 'converged': converged, 'jacobian': jp,
                'residual': r}

    def best_onset(self, q0, qd0, z):
        """
        Return the onset on a half-frame grid of its range that fits a plan best (0: held).

        The misfit is kinked in the onset wherever a frame crosses it, so a local fit that
        starts at 0 stops at the first kink when the movement began several frames after
        the segment's start; the plan does not depend on its onset, so the grid costs
        residuals only, no forward solve.
        """
        if not self.free_onset or self.t.size < 2:
            return 0.0
        step = 0.5 * float(np.median(np.diff(self.t)))
        lo, hi = self.onset_bounds
        grid = np.unique(np.r_[np.arange(0.0, lo - 1e-12, -step), np.arange(0.0, hi + 1e-12,
                                                                            step)])
        costs = [float(r @ r) for r in (self.residual(q0, qd0, z, d, jac=False)[0]
                                        for d in grid)]
        return float(grid[int(np.argmin(costs))])

    def profile(self, cand, weights=(0, 1), delta_log10=PROFILE_DELTA_LOG10,
                share=PROFILE_SOLVES):
        """
        Likelihood-ratio check of each weight: the misfit with it moved, the rest refitted.

        The local standard errors come from the curvature of the misfit at the estimate; on
        the plateaus of this misfit surface (a weight whose effect on the motion saturates,
        e.g. w_v once the hand stops anyway) they are too small by an order of magnitude
        (1 mm noise on simulated reaches: errors of 8 standard errors in the median). Here
        log10 w_j is held at the estimate -/+ ``delta_log10`` (clipped to the search's
        bounds) while the other weight, the start state and the onset are refitted
        (:meth:`levenberg_marquardt` with ``fixed=j``, from the estimate's state and
        solution); the rise of the sum of squares in units of the residual variance
        s^2 = |r|^2 / (m - p) is the likelihood-ratio statistic of the two values. These
        solves count against no budget.

        Parameters
        ----------
        cand : dict
            'theta', 'q0', 'qd0', 'delta', 'z' and 'residual' of the estimate.
        weights : tuple of int
            The weights to check (0: w_p, 1: w_v); the others are reported as (nan, nan)
            and not identifiable.
        delta_log10 : float
            How far each weight is moved, decades.
        share : int
            Forward solves per refit.

        Returns
        -------
        dict
            'w_p', 'w_v': (rise below, rise above) in chi-square units (nan when no forward
            solve converged there), 'identifiable': per weight, both rises at least
            ``PROFILE_CHI2``.

        """
        r = np.asarray(cand['residual'], dtype=float)
        cost = float(r @ r)
        s2 = max(cost / max(r.size - self.n_params, 1), ROUNDING_MISFIT_M ** 2)
        out = {}
        for j, name in enumerate(('w_p', 'w_v')):
            rises = []
            for sign in ((-1.0, 1.0) if j in weights else ()):
                theta = np.array(cand['theta'], dtype=float)
                theta[j] = np.clip(theta[j] + sign * delta_log10 * math.log(10.0),
                                   self.lo, self.hi)
                self.solve_limit = max(self.solve_limit, self.solves + share)
                res = self.levenberg_marquardt(
                    theta, cand['z'], share=share, fixed=j,
                    state=(cand['q0'], cand['qd0'], cand.get('delta', 0.0)),
                    stop_below=cost + PROFILE_CHI2 * s2)
                rises.append(math.nan if res is None else
                             (float(res['residual'] @ res['residual']) - cost) / s2)
            out[name] = tuple(rises) if rises else (math.nan, math.nan)
        out['identifiable'] = tuple(bool(all(x >= PROFILE_CHI2 for x in out[n]))
                                    for n in ('w_p', 'w_v'))
        return out

    def scan(self, cold=False):
        """
        Misfit of forward solutions on the coarse weight grid; best (theta, z) or None.

        The forward solves are warm-started along the grid (continuation, one branch of
        solutions), or with ``cold`` solved from the solver's own starting guesses at every
        grid point (its best local optimum: the motion the forward model predicts).

        Parameters
        ----------
        cold : bool
            Cold-start every forward solve.

        Returns
        -------
        tuple or None
            (theta, z) of the grid point that fits best.

        """
        fit, grid_log10 = self.fit, self.grid_log10
        best, z_prev = None, None
        for i, lwv in enumerate(grid_log10[1]):
            row = grid_log10[0] if i % 2 == 0 else grid_log10[0][::-1]   # snake order
            for lwp in row:
                theta = math.log(10.0) * np.array([lwp, lwv])
                z = self.forward(fit.q0, fit.qd0, None if cold else z_prev, theta)
                if z is None:
                    z_prev = None
                    continue
                z_prev = z
                r, _ = self.residual(fit.q0, fit.qd0, z, jac=False)
                cost = float(r @ r)
                if best is None or cost < best[2]:
                    best = (theta, z, cost)
        return None if best is None else best[:2]

    def globally_optimal(self, cand):
        """
        Whether a fitted trajectory is the forward model's best solution at its weights.

        The forward problem is solved from the solver's own starting guesses (multi-start)
        at the candidate's weights and start state; the fitted trajectory is globally
        optimal when no start converges to a lower cost. This solve does not count against
        the budget.

        Parameters
        ----------
        cand : dict
            A result of :meth:`levenberg_marquardt`.

        Returns
        -------
        bool or None
            None when the check failed.

        """
        x0 = np.concatenate([cand['q0'], cand['qd0']])
        psi = np.exp(cand['theta'])
        try:
            _, j_cold, ok = self.cold_solve(x0, psi[0], psi[1])
            here = self.ocp.objective(self._to_solver_z(cand['q0'], cand['qd0'], cand['z']),
                                      x0, self.target, psi[0], psi[1])
        except (ValueError, FloatingPointError):
            return None
        return bool(not ok or j_cold >= here - 1e-6 * max(abs(here), 1.0))

    def solve(self, psi0):
        """
        Run the refinement from starting weights.

        Parameters
        ----------
        psi0 : array_like
            (2,) starting weights, the linear estimate (a zero weight starts at 10^2 for
            w_p, 10 for w_v).

        Returns
        -------
        fit : CubicFit
            The optimal cubic found (its t_f is the model's); ``fit`` when none was found.
        psi : numpy.ndarray
            (2,) weights.
        info : dict
            'iterations', 'solves', 'restarts', 'converged', 'failed', 'misfit_rms' (m),
            'misfit_floor' (m, of ``fit``), 'relative_residual' (misfit over that of a still
            arm, :meth:`still_misfit`), 'at_bound' ('lower'/'upper'/'' per weight),
            'jacobian' (d residual / d (theta, q0, qd0, delta) at the solution), 'residual',
            'onset_shift_s' (the plan's onset after the segment's first frame),
            'onset_at_bound' ('lower'/'upper'/'': the onset ran to a bound of its range),
            'globally_optimal' (None without ``global_check``).

        """
        lo, hi = self.lo, self.hi
        floor = self.misfit_floor()
        still = self.still_misfit()
        psi0 = np.asarray(psi0, dtype=float)
        start = np.where(psi0 > 0.0, psi0, np.array([1e2, 1e1]))
        best = self.levenberg_marquardt(np.clip(np.log(start), lo, hi), self.fit.z.copy(),
                                        share=self.max_solves // 3)
        good = best is not None and best['misfit'] <= 1.2 * floor + 1e-9
        if good and not best['converged']:
            # on the right track but stopped by its share: go on with the whole budget
            more = self.levenberg_marquardt(best['theta'], best['z'],
                                            state=(best['q0'], best['qd0'], best['delta']))
            if more is not None and more['misfit'] <= best['misfit']:
                best = more
        n_restart = 0
        if not good:
            # coarse scan of the weight grid (warm-started continuation along it) for a
            # start in the right basin, then the local fit from the best grid point
            scan = self.scan()
            n_restart = 1
            if scan is not None:
                cand = self.levenberg_marquardt(scan[0], scan[1])
                if cand is not None and (best is None or cand['misfit'] < best['misfit']):
                    best = cand
        globally_optimal = None
        if best is not None and self.global_check:
            globally_optimal = self.globally_optimal(best)
            if globally_optimal is False:
                # the fit followed a branch of local optima that the forward model does
                # not predict at these weights: restart from the best grid point of the
                # forward model's own (cold-started) solutions, with a budget of its own
                n_grid = len(self.grid_log10[0]) * len(self.grid_log10[1])
                self.solve_limit = self.solves + n_grid + self.max_solves
                n_restart += 1
                scan = self.scan(cold=True)
                cand = None if scan is None else self.levenberg_marquardt(scan[0], scan[1])
                if cand is not None:
                    cand_global = self.globally_optimal(cand)
                    if cand_global is not False:
                        best, globally_optimal = cand, cand_global
        if best is None:
            info = {'iterations': 0, 'solves': self.solves, 'restarts': n_restart,
                    'converged': False, 'failed': True, 'misfit_rms': math.nan,
                    'misfit_floor': floor, 'relative_residual': math.nan,
                    'at_bound': ('', ''), 'globally_optimal': None}
            return self.fit, start, info
        theta = best['theta']
        info = {'globally_optimal': globally_optimal,
                'iterations': best['iterations'], 'solves': self.solves,
                'restarts': n_restart, 'converged': best['converged'], 'failed': False,
                'jacobian': best['jacobian'], 'residual': best['residual'],
                'misfit_rms': best['misfit'], 'misfit_floor': floor,
                'onset_shift_s': best['delta'],
                'onset_at_bound': (_bound_side(best['delta'], *self.onset_bounds)
                                   if self.free_onset else ''),
                'relative_residual': best['misfit'] / still if still > 0.0 else math.nan,
                'at_bound': tuple(_bound_side(v, lo, hi) for v in theta)}
        out_fit = CubicFit(q0=best['q0'], qd0=best['qd0'], z=best['z'],
                           rms=np.array([best['misfit']]))
        return out_fit, np.exp(theta), info
