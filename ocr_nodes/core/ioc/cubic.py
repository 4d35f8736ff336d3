"""
Inverse optimal control consistent with the cubic forward solver (sec. 2.1.1, ch. 3).

:class:`CubicIOC` evaluates the Lagrangian of the forward problem and its derivatives with
respect to the start state and the cubic's coefficients, and estimates the weights
('cubic': the stationarity conditions of the solver's cubic family, linear in psi and in
the multipliers of its active bounds; 'ml': :meth:`CubicIOC.refine`, the forward-optimal
trajectory that fits the tracked segment directions best).
"""
import math
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.ioc.cubic_fit import CubicFit, direction_function, direction_residuals
from ocr_nodes.core.ioc.diagnostics import (cartesian_target, diagnostics, drop_negligible,
                                            make_estimate, nnls_small, W_MAX)
from ocr_nodes.core.ocp.costs import cost_class, trapezoid_weights


class CubicIOC:
    """
    Inverse optimal control consistent with the cubic forward parameterisation.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model.
    action : {'reach', 'punch'}
        Cost structure, eq. (2.7)/(3.11) or (2.8)/(3.12).
    n_points : int
        Grid size M on which the torques and the energy of eq. (2.3) are evaluated (must
        match the forward solver's).
    compile_mode : {'auto', True, False}
        Compile the per-grid-point derivatives to C (as the forward solver does, cached on
        disk); 'auto' falls back to CasADi's virtual machine without a compiler.

    """

    def __init__(self, arm, action, n_points=101, compile_mode='auto'):
        self.arm = arm
        self.action = action
        self.cost = cost_class(action)
        self.n_points = m = int(n_points)
        self.compiled = False
        nq = arm.nq
        nw = 4 * nq + 1
        ncart = int(arm.f_fk.size1_out(0))
        # w = (q0, qd0, b2, b3, t_f): start state and the forward decision vector z
        w = ca.SX.sym('w', nw)
        c = ca.SX.sym('c', ncart)
        q0, qd0 = w[:nq], w[nq:2 * nq]
        b2, b3, tf = w[2 * nq:3 * nq], w[3 * nq:4 * nq], w[4 * nq]
        # energy of eq. (2.3) per grid point: wk t_f |u_k|^2, wk = c_k / (2 (M - 1))
        sk = ca.SX.sym('s')
        wk = ca.SX.sym('wk')
        q = q0 + qd0 * tf * sk + b2 * sk ** 2 + b3 * sk ** 3
        qd = qd0 + (2.0 * b2 * sk + 3.0 * b3 * sk ** 2) / tf
        qdd = (2.0 * b2 + 6.0 * b3 * sk) / tf ** 2
        e_k = wk * tf * ca.sumsqr(arm.f_id(q, qd, qdd))
        hess_k, grad_k = ca.hessian(e_k, w)
        point = ca.Function('ocr_ioc_point_%s_%d' % (action, nq), [w, sk, wk],
                            [e_k, grad_k, hess_k])
        x_f = ca.vertcat(q0 + qd0 * tf + b2 + b3, qd0 + (2.0 * b2 + 3.0 * b3) / tf)
        h = ca.vertcat(*self.cost.features(arm, x_f, c))
        jac_h = ca.jacobian(h, w)
        hess_hp = ca.hessian(h[0], w)[0]
        hess_hv = ca.hessian(h[1], w)[0]
        terminal = ca.Function('ioc_terminal', [w, c], [h, jac_h, hess_hp, hess_hv])
        compiled = None
        if compile_mode:
            try:
                from ocr_nodes.core.codegen import compile_function
            except ImportError:           # pragma: no cover - forward.py ships with core
                compile_function = None
            if compile_function is not None:
                compiled = compile_function(point)
            if compiled is None and compile_mode is True:
                raise RuntimeError('could not compile the per-point derivatives')
        self.compiled = compiled is not None
        s_row = ca.DM(np.linspace(0.0, 1.0, m)).T
        w_row = ca.DM(trapezoid_weights(m) / (2.0 * (m - 1))).T
        wm = ca.MX.sym('w', nw)
        cm = ca.MX.sym('c', ncart)
        psi = ca.MX.sym('psi', 2)
        mapped = (compiled or point).map('ioc_points', 'serial', m, [0], [0, 1, 2])
        energy, g_e, h_e = mapped(wm, s_row, w_row)
        hv, jh, hhp, hhv = terminal(wm, cm)
        lag = ca.dot(psi, hv) + energy
        grad = ca.mtimes(jh.T, psi) + g_e
        hess = psi[0] * hhp + psi[1] * hhv + h_e
        #: (w, psi, c) -> L, grad_w L, hess_w L, G = dh/dz (nz x 2), grad_z E, E, h
        self.f_all = ca.Function('cubic_ioc', [wm, psi, cm],
                                 [lag, grad, hess, jh[:, 2 * nq:].T, g_e[2 * nq:], energy, hv])

    @staticmethod
    def _w(q0, qd0, z):
        return np.concatenate([q0, qd0, z])

    def evaluate(self, q0, qd0, z, psi, target):
        """
        Lagrangian J = psi . h + E of the forward problem and its derivatives.

        Parameters
        ----------
        q0, qd0 : array_like
            (nq,) start state.
        z : array_like
            (2 nq + 1,) (b2, b3, t_f).
        psi : array_like
            (2,) weights.
        target : array_like
            Target hand position.

        Returns
        -------
        dict
            'J', 'grad' (4 nq + 1, w.r.t. w = (q0, qd0, z)), 'hess' (4 nq + 1 square), 'G'
            (2 nq + 1, 2), 'grad_energy_z', 'energy', 'features'.

        """
        c = cartesian_target(self.arm, target)
        out = self.f_all(self._w(q0, qd0, z), np.asarray(psi, dtype=float), c)
        keys = ('J', 'grad', 'hess', 'G', 'grad_energy_z', 'energy', 'features')
        vals = [np.asarray(v) for v in out]
        res = dict(zip(keys, vals))
        res['J'] = float(res['J'].ravel()[0])
        res['energy'] = float(res['energy'].ravel()[0])
        res['grad'] = res['grad'].ravel()
        res['grad_energy_z'] = res['grad_energy_z'].ravel()
        res['features'] = res['features'].ravel()
        return res

    def system(self, fit, target):
        """
        Reduced system G psi = r of the stationarity conditions at a cubic.

        Parameters
        ----------
        fit : CubicFit
            The cubic (start state and z).
        target : array_like
            Target hand position.

        Returns
        -------
        g : numpy.ndarray
            (2 nq + 1, 2) gradients of h_p, h_v with respect to z.
        r : numpy.ndarray
            (2 nq + 1,) minus the energy gradient.
        energy : float
            Energy term of eq. (2.3).
        features : numpy.ndarray
            (2,) unweighted terminal features (h_p, h_v).

        """
        ev = self.evaluate(fit.q0, fit.qd0, fit.z, np.zeros(2), target)
        return ev['G'], -ev['grad_energy_z'], ev['energy'], ev['features']

    def active_constraints(self, fit, tol=1e-4):
        """
        Gradients of the forward solver's bounds that are active on a cubic.

        The forward solver (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`) bounds the final
        posture and joint velocities (a box on its decision vector), t_f, and the joint
        angles and velocities at the interior grid points ("loose lower and upper bounds on
        the value of state", sec. 2.1.1). A solution with an active bound is stationary only
        up to that bound's multiplier.

        Parameters
        ----------
        fit : CubicFit
            The cubic.
        tol : float
            A constraint c >= 0 counts as active below this value (rad, rad/s, log s).

        Returns
        -------
        numpy.ndarray
            (2 nq + 1, n_active) columns -grad_z c_i of the active constraints (with their
            multipliers mu_i >= 0 the stationarity reads G psi - sum mu_i grad c_i = -grad E).
        list of str
            Their descriptions.

        """
        ocp = self.forward_solver()
        nq = self.arm.nq
        nz = 2 * nq + 1
        b2, b3, tf = fit.z[:nq], fit.z[nq:2 * nq], fit.z[2 * nq]
        q0, qd0 = fit.q0, fit.qd0
        lo_p, hi_p, vmax = ocp.path_bounds_for(np.concatenate([q0, qd0]))
        s = ocp.s_grid[1:, None]                                       # (K, 1), k = 2..M
        final = np.zeros((s.shape[0], 1), dtype=bool)
        final[-1] = True
        lo = np.where(final, ocp.z_lower[:nq], lo_p)
        hi = np.where(final, ocp.z_upper[:nq], hi_p)
        vhi = np.where(final, ocp.z_upper[nq:2 * nq], vmax)
        q = q0 + qd0 * tf * s + b2 * s ** 2 + b3 * s ** 3              # (K, nq)
        qd = qd0 + (2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf
        # gradients w.r.t. (b2_j, b3_j, tf) of q_j(s) and qd_j(s): (K, nq, 3)
        dq = np.stack(np.broadcast_arrays(s ** 2, s ** 3, qd0 * s), axis=-1)
        dv = np.stack(np.broadcast_arrays(2.0 * s / tf, 3.0 * s ** 2 / tf,
                                          -(2.0 * b2 * s + 3.0 * b3 * s ** 2) / tf ** 2),
                      axis=-1)
        values = np.stack([q - lo, hi - q, qd + vhi, vhi - qd])       # (4, K, nq)
        grads = np.stack([dq, -dq, dv, -dv])                           # (4, K, nq, 3)
        labels = ('q >= lo', 'q <= hi', 'qd >= -vmax', 'qd <= vmax')
        cols, names = [], []
        for c_i, k, j in zip(*np.nonzero(values < tol)):
            col = np.zeros(nz)
            col[[j, nq + j, 2 * nq]] = -grads[c_i, k, j]
            cols.append(col)
            names.append(f'{labels[c_i]}, joint {j}, s = {float(s[k, 0]):.2f}')
        dt = np.zeros(2 * nq + 1)
        dt[2 * nq] = 1.0
        for value, grad, label in ((tf - ocp.tf_bounds[0], dt, 'tf >= tf_min'),
                                   (ocp.tf_bounds[1] - tf, -dt, 'tf <= tf_max')):
            if value < tol * tf:
                cols.append(-grad)
                names.append(label)
        mat = np.stack(cols, axis=1) if cols else np.zeros((2 * nq + 1, 0))
        return mat, names

    def estimate(self, fit, target, bounds=True):
        """
        Estimate (w_p, w_v) from a cubic trajectory.

        Parameters
        ----------
        fit : CubicFit
            From :func:`fit_cubic` (or the forward solver's own start state and z).
        target : array_like
            Target hand position.
        bounds : bool
            Account for the forward solver's active bounds (:meth:`active_constraints`)
            with non-negative multipliers.

        Returns
        -------
        IOCEstimate
            Weights and diagnostics; ``residuals`` is left empty here (see
            :meth:`KKTIOC.residuals_at` for the thesis's blocks at this estimate);
            ``extra['active_bounds']`` lists the active bounds used.

        """
        t0 = time.perf_counter()
        g, r, energy, h = self.system(fit, target)
        g = drop_negligible(g, r)
        active, names = self.active_constraints(fit) if bounds else (np.zeros((g.shape[0], 0)),
                                                                     [])
        g_aug = np.concatenate([g, active], axis=1)
        if g_aug.shape[1] <= 6:
            sol = nnls_small(g_aug, r)
        else:
            from scipy.optimize import nnls
            sol = nnls(g_aug, r)[0]
        psi = np.minimum(sol[:2], W_MAX)
        diag = diagnostics(g, r - active @ sol[2:], psi)
        if names:
            # the weights are identifiable only if the bound multipliers do not take over
            # their effect: judge on the augmented system
            diag_aug = diagnostics(g_aug, r, sol)
            diag['identifiable'] = tuple(a and b for a, b in zip(diag['identifiable'],
                                                                 diag_aug['identifiable'][:2]))
            diag['condition_number'] = max(diag['condition_number'],
                                           diag_aug['condition_number'])
            diag['relative_residual'] = diag_aug['relative_residual']
        return make_estimate(psi, {}, diag, 'cubic', (time.perf_counter() - t0) * 1e3,
                             extra={'energy': energy, 'features': h.tolist(),
                                    'active_bounds': names,
                                    'multipliers': sol[2:].tolist()})

    def forward_solver(self):
        """Return the forward solver (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`), built once."""
        if getattr(self, '_ocp', None) is None:
            from ocr_nodes.core.ocp.cubic import CubicOCP
            self._ocp = CubicOCP(self.arm, self.action, M=self.n_points)
        return self._ocp

    def coarse_solver(self):
        """Return the 21-point forward problem of :meth:`_cold_solve` (built once)."""
        if getattr(self, '_coarse', None) is None:
            from ocr_nodes.core.ocp.cubic import CubicOCP
            fine = self.forward_solver()
            self._coarse = (fine if self.n_points <= 21 else
                            CubicOCP(self.arm, self.action, M=21, tf_bounds=fine.tf_bounds))
        return self._coarse

    def _cold_solve(self, x0, target, w_p, w_v):
        """
        Multi-start forward solve, its starts run on a coarse grid, polished on the fine one.

        The solver's starting guesses are solved on a 21-point grid
        (a fifth of the work; the competing local optima of the punch are the same there),
        the best converged one is then solved warm on this estimator's grid.

        Returns
        -------
        tuple
            (z in the solver's form, J, success).

        """
        z, _, ok = self.coarse_solver().solve_z(x0, target, w_p, w_v)[:3]
        if not ok:
            return z, math.nan, False
        return self.forward_solver().solve_z(x0, target, w_p, w_v, warm=z)[:3]

    def _to_solver_z(self, q0, qd0, z):
        """(b2, b3, t_f) -> the solver's endpoint form (q_f, qd_f, log t_f)."""
        nq = self.arm.nq
        b2, b3, tf = z[:nq], z[nq:2 * nq], z[2 * nq]
        return np.concatenate([q0 + qd0 * tf + b2 + b3, qd0 + (2.0 * b2 + 3.0 * b3) / tf,
                               [math.log(tf)]])

    def _from_solver_z(self, q0, qd0, zs):
        from ocr_nodes.core.ocp.cubic import cubic_coefficients
        _, v0, b2, b3, tf = cubic_coefficients(np.concatenate([q0, qd0]), zs, self.arm.nq)
        return np.concatenate([b2, b3, [float(tf)]])

    def _scan(self, fit, target, grid_log10, forward, residual, cold=False):
        """
        Misfit of forward solutions on a coarse weight grid; best (theta, z) or None.

        The forward solves are warm-started along the grid (continuation, one branch of
        solutions), or with ``cold`` solved from the solver's own starting guesses at every
        grid point (its best local optimum: the motion the forward model predicts).
        """
        best, z_prev = None, None
        for i, lwv in enumerate(grid_log10[1]):
            row = grid_log10[0] if i % 2 == 0 else grid_log10[0][::-1]   # snake order
            for lwp in row:
                theta = math.log(10.0) * np.array([lwp, lwv])
                out = forward(fit.q0, fit.qd0, None if cold else z_prev, theta)
                if out is None:
                    z_prev = None
                    continue
                z_prev = out[0]
                r, _ = residual(fit.q0, fit.qd0, out[0], jac=False)
                cost = float(r @ r)
                if best is None or cost < best[2]:
                    best = (theta, out[0], cost)
        return None if best is None else best[:2]

    def _globally_optimal(self, cand, target):
        """
        Whether a fitted trajectory is the forward model's best solution at its weights.

        The forward problem is solved from the solver's own starting guesses (multi-start)
        at the candidate's weights and start state; the fitted trajectory is globally
        optimal when no start converges to a lower cost. None when the check failed.
        """
        ocp = self.forward_solver()
        x0 = np.concatenate([cand['q0'], cand['qd0']])
        psi = np.exp(cand['theta'])
        try:
            _, j_cold, ok = self._cold_solve(x0, target, psi[0], psi[1])
            here = ocp.objective(self._to_solver_z(cand['q0'], cand['qd0'], cand['z']),
                                 x0, target, psi[0], psi[1])
        except (ValueError, FloatingPointError):
            return None
        return bool(not ok or j_cold >= here - 1e-6 * max(abs(here), 1.0))

    def refine(self, t, dirs, fit, target, psi0, max_iter=15, log10_bounds=(-3.0, 6.0),
               tol=None, max_solves=60, max_time_s=1.0,
               grid_log10=((0.0, 1.0, 2.0, 3.0, 4.0), (0.0, 1.5, 3.0)), global_check=False,
               global_max_time_s=10.0):
        """
        Maximum-likelihood weights: the optimal trajectory that best fits the tracked arm.

        Solves

            min_{theta, q0, qd0}  1/2 sum_t sum_s L_s^2 |n_s(q(t)) - n_obs_s(t)|^2,
            q(t) = cubic (q0, qd0, z*),  z* = the forward solution for psi = exp(theta)
            from the start state (q0, qd0) (sec. 2.1.1, :class:`CubicOCP`),

        i.e. the weight pair (and start state) whose optimal trajectory explains the
        observed segment directions best; tracker noise enters through positions only, so
        this is the maximum-likelihood estimate under isotropic position noise. The forward
        solutions are warm-started Newton solves of the project's forward solver; their
        sensitivities follow from the implicit-function theorem,
        dz*/dp = -H_zz^-1 d(grad_z J)/dp, so the outer problem is a 2 + 2 nq parameter
        Levenberg-Marquardt fit. It starts from ``psi0`` (the linear estimate); for data on
        the optimal family that is already the solution. The optimal cubic cannot fit
        better than the unconstrained cubic ``fit``: when the solution misfits clearly more
        (20 %), the misfit is scanned on the coarse weight grid ``grid_log10`` (forward
        solves warm-started along the grid) and the local fit restarted from the best grid
        point; the better of the two is kept.

        Parameters
        ----------
        t : array_like
            (T,) frame times from the segment start, s.
        dirs : list of tuple
            Observed segment directions, as for :func:`fit_cubic_directions`.
        fit : CubicFit
            The unconstrained cubic fit of the directions (start point, misfit floor).
        target : array_like
            Target hand position.
        psi0 : array_like
            (2,) starting weights (a zero weight starts at 10^2 for w_p, 10 for w_v).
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
            Budget of forward solves.
        max_time_s : float
            Wall-clock budget, s (checked before each forward solve).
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
        global_max_time_s : float
            Wall-clock budget of that restart, s (a cold punch solve costs 0.1-0.3 s).

        Returns
        -------
        fit : CubicFit
            The optimal cubic found (its t_f is the model's).
        psi : numpy.ndarray
            (2,) weights.
        info : dict
            'iterations', 'solves', 'restarts', 'converged', 'failed', 'misfit_rms' (m),
            'misfit_floor' (m, of ``fit``), 'at_bound' ('lower'/'upper'/'' per weight),
            'jacobian' (d residual / d (theta, q0, qd0) at the solution), 'residual',
            'globally_optimal' (None without ``global_check``).

        """
        nq = self.arm.nq
        c = cartesian_target(self.arm, target)
        ocp = self.forward_solver()
        self.coarse_solver()   # built (compiled) before the clock of the budget starts
        dfun = direction_function(nq)
        t = np.asarray(t, dtype=float)
        lo, hi = (math.log(10.0) * b for b in log10_bounds)
        solves = [0]
        budget = [max_solves, time.perf_counter() + float(max_time_s)]   # solves, deadline

        def exhausted():
            return solves[0] >= budget[0] or time.perf_counter() > budget[1]

        def forward(q0_, qd0_, z_guess, th_):
            """Forward solution (my z) and a function of its derivatives, or None."""
            if exhausted():
                return None
            solves[0] += 1
            x0 = np.concatenate([q0_, qd0_])
            psi_ = np.exp(th_)
            try:
                warm = None if z_guess is None else self._to_solver_z(q0_, qd0_, z_guess)
                if warm is not None and np.all(np.isfinite(warm)):
                    zs, _, success = ocp.solve_z(x0, c, psi_[0], psi_[1], warm=warm)[:3]
                else:
                    zs, _, success = self._cold_solve(x0, c, psi_[0], psi_[1])
            except (ValueError, FloatingPointError):
                return None
            if not success:
                return None
            z_ = self._from_solver_z(q0_, qd0_, np.asarray(zs, dtype=float))
            return z_, lambda: self.evaluate(q0_, qd0_, z_, psi_, c)

        def residual(q0_, qd0_, z_, jac=True):
            tf_ = z_[-1]
            s_ = t / tf_
            b2, b3 = z_[:nq], z_[nq:2 * nq]
            q = q0_ + qd0_ * t[:, None] + b2 * s_[:, None] ** 2 + b3 * s_[:, None] ** 3
            n_u, n_f, dn_u, dn_f = dfun(q)
            factors = np.stack([np.ones_like(t), t, s_ ** 2, s_ ** 3], axis=1)
            dq_dtf = -(2.0 * b2 * s_[:, None] ** 2 + 3.0 * b3 * s_[:, None] ** 3) / tf_
            res, jacs = [], []
            for n_obs, length, which in dirs:
                model, dmod = (n_u, dn_u) if which == 'upper' else (n_f, dn_f)
                ok = np.all(np.isfinite(n_obs), axis=1)
                res.append((length * (model - n_obs))[ok].ravel())
                if jac:    # columns: q0, qd0, b2, b3 (nq each), tf
                    dm = length * dmod[ok]                                      # (T, d, nq)
                    blocks = dm[:, :, None, :] * factors[ok][:, None, :, None]  # (T,d,4,nq)
                    d_tf = np.einsum('tdj,tj->td', dm, dq_dtf[ok])
                    jacs.append(np.concatenate(
                        [blocks.reshape(dm.shape[0], dm.shape[1], -1), d_tf[:, :, None]],
                        axis=2).reshape(-1, 4 * nq + 1))
            r = np.concatenate(res)
            return r, (np.concatenate(jacs) if jac else None)

        def run(theta, z_guess, share=None):
            limit = budget[0] if share is None else solves[0] + share
            q0, qd0 = fit.q0.copy(), fit.qd0.copy()
            out = forward(q0, qd0, z_guess, theta)
            if out is None and z_guess is not None:
                out = forward(q0, qd0, None, theta)
            if out is None:
                return None
            z, ev = out[0], out[1]()
            r, jr = residual(q0, qd0, z)
            cost = float(r @ r)
            mu, it, converged = 1e-3, 0, False
            rel_tol = (0.01 / max(r.size - 2 - 2 * nq, 1)) if tol is None else float(tol)

            def outer_jacobian(ev_, theta_, jr_):
                hzz = ev_['hess'][2 * nq:, 2 * nq:]
                ds_dp = np.concatenate([ev_['G'] * np.exp(theta_)[None, :],
                                        ev_['hess'][2 * nq:, :2 * nq]], axis=1)
                dz_dp_ = -np.linalg.solve(hzz, ds_dp)                       # (nz, 2 + 2nq)
                jp_ = jr_[:, 2 * nq:] @ dz_dp_
                jp_[:, 2:] += jr_[:, :2 * nq]
                return jp_, dz_dp_

            for it in range(1, max_iter + 1):
                try:
                    jp, dz_dp = outer_jacobian(ev, theta, jr)
                except np.linalg.LinAlgError:
                    break
                jtj = jp.T @ jp
                grad_p = jp.T @ r
                dscale = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))),
                                                              1e-300))
                accepted = False
                while not exhausted() and solves[0] < limit and mu <= 1e8:
                    step = -np.linalg.solve(jtj + mu * np.diag(dscale), grad_p)
                    th_t = np.clip(theta + step[:2], lo, hi)
                    p_step = np.concatenate([th_t - theta, step[2:]])
                    q0_t, qd0_t = q0 + step[2:2 + nq], qd0 + step[2 + nq:]
                    z_guess = z + dz_dp @ p_step
                    if not z_guess[-1] > 0.05 * z[-1]:
                        z_guess = z.copy()
                    out = forward(q0_t, qd0_t, z_guess, th_t)
                    if out is not None:
                        r_t, _ = residual(q0_t, qd0_t, out[0], jac=False)
                        cost_t = float(r_t @ r_t)
                        if cost_t < cost:
                            accepted = True
                            break
                    mu *= 10.0
                if not accepted:
                    converged = mu > 1e8
                    break
                rel = (cost - cost_t) / max(cost, 1e-300)
                theta, q0, qd0 = th_t, q0_t, qd0_t
                z, ev = out[0], out[1]()
                r, jr = residual(q0, qd0, z)
                cost = cost_t
                mu = max(mu / 10.0, 1e-9)
                if rel < rel_tol or cost < 1e-24:
                    converged = True
                    break
            misfit = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
            try:
                jp = outer_jacobian(ev, theta, jr)[0]
            except np.linalg.LinAlgError:
                jp = np.full((r.size, 2 + 2 * nq), np.nan)
            return {'q0': q0, 'qd0': qd0, 'z': z, 'theta': theta, 'misfit': misfit,
                    'iterations': it, 'converged': converged, 'jacobian': jp,
                    'residual': r}

        vand = np.vander(t / fit.tf, 4, increasing=True)
        coef = np.stack([fit.q0, fit.qd0 * fit.tf, fit.z[:nq], fit.z[nq:2 * nq]])
        floor = float(np.sqrt(np.mean(direction_residuals(vand, coef, dirs, dfun,
                                                          jac=False)[0] ** 2)))
        psi0 = np.asarray(psi0, dtype=float)
        start = np.where(psi0 > 0.0, psi0, np.array([1e2, 1e1]))
        best = run(np.clip(np.log(start), lo, hi), fit.z.copy(), share=max_solves // 3)
        n_restart = 0
        if best is None or best['misfit'] > 1.2 * floor + 1e-9:
            # coarse scan of the weight grid (warm-started continuation along it) for a
            # start in the right basin, then the local fit from the best grid point
            scan = self._scan(fit, c, grid_log10, forward, residual)
            n_restart = 1
            if scan is not None:
                cand = run(scan[0], scan[1])
                if cand is not None and (best is None or cand['misfit'] < best['misfit']):
                    best = cand
        globally_optimal = None
        if best is not None and global_check:
            globally_optimal = self._globally_optimal(best, c)
            if globally_optimal is False:
                # the fit followed a branch of local optima that the forward model does
                # not predict at these weights: restart from the best grid point of the
                # forward model's own (cold-started) solutions, with a budget of its own
                n_grid = len(grid_log10[0]) * len(grid_log10[1])
                budget[0] = solves[0] + n_grid + max_solves
                budget[1] = time.perf_counter() + float(global_max_time_s)
                n_restart += 1
                scan = self._scan(fit, c, grid_log10, forward, residual, cold=True)
                cand = None if scan is None else run(scan[0], scan[1])
                if cand is not None:
                    cand_global = self._globally_optimal(cand, c)
                    if cand_global is not False:
                        best, globally_optimal = cand, cand_global
        if best is None:
            info = {'iterations': 0, 'solves': solves[0], 'restarts': n_restart,
                    'converged': False, 'failed': True, 'misfit_rms': math.nan,
                    'misfit_floor': floor, 'at_bound': ('', ''), 'globally_optimal': None}
            return fit, start, info
        theta = best['theta']
        info = {'globally_optimal': globally_optimal,
                'iterations': best['iterations'], 'solves': solves[0], 'restarts': n_restart,
                'converged': best['converged'], 'failed': False,
                'jacobian': best['jacobian'], 'residual': best['residual'],
                'misfit_rms': best['misfit'], 'misfit_floor': floor,
                'at_bound': tuple('lower' if v <= lo + 1e-9 else ('upper' if v >= hi - 1e-9
                                                                  else '') for v in theta)}
        out_fit = CubicFit(q0=best['q0'], qd0=best['qd0'], z=best['z'],
                           rms=np.array([best['misfit']]))
        return out_fit, np.exp(theta), info
