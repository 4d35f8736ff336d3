"""
Inverse optimal control consistent with the cubic forward solver (sec. 2.1.1, ch. 3).

:class:`CubicIOC` evaluates the Lagrangian of the forward problem and its derivatives with
respect to the start state and the cubic's coefficients, finds the forward solver's bounds
that are active on a cubic, and estimates the weights by the stationarity conditions of the
solver's cubic family, linear in psi and in the multipliers of its active bounds ('cubic').
It builds the forward solvers (once) that the maximum-likelihood refinement
(:mod:`ocr_nodes.core.ioc.ml`, 'ml') solves with.
"""
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import numeric as _numeric
from ocr_nodes.core.ioc.defaults import CUBIC_POINTS, CUBIC_QUADRATURE
from ocr_nodes.core.ioc.diagnostics import (cartesian_target, diagnostics, drop_negligible,
                                            make_estimate, nnls_small, W_MAX)
from ocr_nodes.core.ocp.costs import cost_class, energy_quadrature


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
        Number of nodes M on which the torques and the energy of eq. (2.3) are evaluated
        (the forward solver's, which this class builds with the same rule).
    quadrature : {'trapezoid', 'gauss'}
        The energy's quadrature (:func:`ocr_nodes.core.ocp.costs.energy_quadrature`).
    compile_mode : {'auto', True, False}
        Compile the per-grid-point derivatives to C (as the forward solver does, cached on
        disk); 'auto' falls back to CasADi's virtual machine without a compiler.

    """

    def __init__(self, arm, action, n_points=CUBIC_POINTS, compile_mode='auto',
                 quadrature=CUBIC_QUADRATURE):
        self.arm = arm
        self.action = action
        self.cost = cost_class(action)
        self.n_points = m = int(n_points)
        self.quadrature = quadrature
        s_nodes, w_nodes, _ = energy_quadrature(m, quadrature)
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
        s_row = ca.DM(s_nodes).T
        w_row = ca.DM(w_nodes).T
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
        # the forward solver's endpoint form v = (q0, qd0, q_f, qd_f, log t_f), whose box
        # bounds hold the solver's active constraints: w(v), its Jacobian and the curvature
        # of lam . z(v), for the sensitivities of a solution at its bounds
        v = ca.SX.sym('v', nw)
        lam = ca.SX.sym('lam', 2 * nq + 1)
        vq0, vqd0, qf, qdf = (v[i * nq:(i + 1) * nq] for i in range(4))
        vtf = ca.exp(v[4 * nq])
        a_end = qf - vq0 - vqd0 * vtf            # b2 + b3
        b_end = (qdf - vqd0) * vtf              # 2 b2 + 3 b3
        z_of_v = ca.vertcat(3.0 * a_end - b_end, b_end - 2.0 * a_end, vtf)
        w_of_v = ca.vertcat(vq0, vqd0, z_of_v)
        #: (v, lam) -> dw/dv, hess_v (lam . z(v))
        self.f_endpoint = ca.Function('ioc_endpoint', [v, lam], [
            ca.densify(ca.jacobian(w_of_v, v)),
            ca.densify(ca.hessian(ca.dot(lam, z_of_v), v)[0])])
        # the joint angles and velocities at a path node s, as the path bounds see them
        pb2, pb3 = z_of_v[:nq], z_of_v[nq:2 * nq]
        state_s = ca.vertcat(vq0 + vqd0 * vtf * sk + pb2 * sk ** 2 + pb3 * sk ** 3,
                             vqd0 + (2.0 * pb2 * sk + 3.0 * pb3 * sk ** 2) / vtf)
        mu = ca.SX.sym('mu', 2 * nq)
        #: (v, s, mu) -> (q(s), qd(s)), its Jacobian in v, hess_v (mu . (q(s), qd(s)))
        self.f_path_state = ca.Function('ioc_path_state', [v, sk, mu], [
            state_s, ca.densify(ca.jacobian(state_s, v)),
            ca.densify(ca.hessian(ca.dot(mu, state_s), v)[0])])
        # numeric calls on preallocated arrays: the converting call's DM round trips cost
        # more than these small functions (the 'ml' fit calls them ~100 times)
        self._numeric = {f.name(): _numeric(f)
                         for f in (self.f_all, self.f_endpoint, self.f_path_state)}

    def endpoint(self, v, lam):
        """Return :attr:`f_endpoint` at (v, lam) as numpy arrays (dw/dv, hess_v lam.z(v))."""
        return self._numeric['ioc_endpoint'](v, lam)

    def path_state(self, v, s, mu):
        """Return :attr:`f_path_state` at (v, s, mu) as numpy arrays."""
        return self._numeric['ioc_path_state'](v, s, mu)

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
        vals = self._numeric['cubic_ioc'](self._w(q0, qd0, z), np.asarray(psi, dtype=float), c)
        keys = ('J', 'grad', 'hess', 'G', 'grad_energy_z', 'energy', 'features')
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
        # the path bounds' nodes, then the final posture (s = 1)
        s = np.r_[ocp.path.s, 1.0][:, None]                            # (K, 1)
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
            self._ocp = CubicOCP(self.arm, self.action, M=self.n_points,
                                 quadrature=self.quadrature)
        return self._ocp

    def coarse_solver(self):
        """
        Return the 21-point forward problem of the multi-start solves (built once).

        :meth:`ocr_nodes.core.ioc.ml.MLRefinement.cold_solve` runs the solver's starting
        guesses on it and polishes the best on :meth:`forward_solver`'s grid; a forward
        solver of at most 21 nodes (the default Gauss rule) is its own coarse problem.
        """
        if getattr(self, '_coarse', None) is None:
            from ocr_nodes.core.ocp.cubic import CubicOCP
            fine = self.forward_solver()
            self._coarse = (fine if self.n_points <= 21 else
                            CubicOCP(self.arm, self.action, M=21, tf_bounds=fine.tf_bounds))
        return self._coarse
