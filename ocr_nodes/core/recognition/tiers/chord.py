"""
Real-time receding-horizon solves: chord-Newton steps with an inherited Hessian.

The receding-horizon problem of eq. (4.3) is time-invariant, so each mode has a stationary
policy u = pi_m(x): the solution z*(x0) of the cubic problem of sec. 2.1.1 (decision vector
z = (q_f, qd_f, log tf), :class:`ocr_nodes.core.ocp.cubic.CubicOCP`) depends smoothly on the
start state. Between two observations a particle moves by the planned state at ``dt`` plus
the process noise of eq. (4.6); its previous plan shifted by ``dt`` (``CubicOCP.shift``) is
the optimal plan of the noise-free part, so the new solution is a small correction of it.

Here that correction is computed by chord (simplified Newton) iterations

    z_{j+1} = z_j - H~^-1 g(z_j),

with g the exact gradient of the objective J of eq. (2.3) at the particle's own start state
and H~ the (eigenvalue-modified, positive definite) Hessian of the particle's lineage,
evaluated at the latest exactly converged plan and carried through resampling with the
particle. A gradient costs about an eighth of a Hessian, and a stale H~ changes only the rate,
not the fixed point: the iteration stops only where the projected gradient vanishes, i.e. at
a KKT point of the box-constrained problem. Two gradient evaluations give two steps d0, d1,
the observed contraction rate rho = |d1| / |d0| and the error estimate of the final iterate
z2 = z1 + d1,

    |z2 - z*| <= rho / (1 - rho) |d1|    (linear convergence at rate rho).

A particle is accepted when rho is below ``rho_max`` and the estimate is below ``ztol``,
and J has not risen above its value at the warm start (the descent test: undamped steps can
jump to another KKT point, such as the corner of the joint box, that a descent method from
the same start never reaches); otherwise the caller falls back to full Newton iterations
with exact Hessians and, failing those, to the exact solver. The whole iteration of every
particle runs in generated C (:class:`ChordDriver`, ``-O3``, one call per batch): the
gradient (CasADi code of the arm's objective), the rest of the iteration (BFGS update,
projected step, planned state at ``dt`` and the estimates above: :class:`ChordStep`) and
the acceptance rules, with :meth:`ChordNewton.solve_numpy` as the numpy reference. Batch
gradients alone (:class:`BatchGradient`) are one compiled mapped call, through
``casadi.Function.buffer`` on preallocated arrays, since converting numpy arrays to and
from ``DM`` costs about 55 ns per number.
"""
import ctypes

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import BufferedFunction, compile_fast, compile_fast_source
from ocr_nodes.core.model.lagrangian import cholesky_solve
from ocr_nodes.core.ocp.path_bounds import path_violation


class BatchGradient:
    """
    Objective and gradient of many cubic problems in one mapped compiled call.

    Parameters
    ----------
    ocp : CubicOCP
        Problem whose SX objective ``f_objective(z, p)`` (eq. (2.3)) is differentiated.
    widths : tuple of int
        Widths of the mapped functions (built once); a batch is split into the widest maps
        that fit, the rest padded. Each width is one compilation (about 3 s for the 3D arm
        at M = 21, repeated for every new arm, i.e. subject height); one width of 64 costs
        little padding.
    use_compiler : bool
        Compile the gradient to C (else CasADi's virtual machine).
    buffered : bool
        Call the maps through ``casadi.Function.buffer`` on preallocated arrays, one set
        per thread (:class:`~ocr_nodes.core.codegen.BufferedFunction`: no numpy <-> DM
        conversion).

    """

    def __init__(self, ocp, widths=(64,), use_compiler=True, buffered=True):
        self.nz = int(ocp.nz)
        self.n_params = int(ocp.n_params)
        z = ca.SX.sym('z', self.nz)
        p = ca.SX.sym('p', self.n_params)
        objective = ocp.f_objective(z, p)
        tag = '%s_%d_%d' % (ocp.action, ocp.M, ocp.nq)
        fun = ca.Function('ocr_batch_grad_' + tag, [z, p],
                          [objective, ca.gradient(objective, z)])
        #: (z, p) -> (J, g) of one problem (SX), for :class:`ChordDriver`
        self.function = fun
        self.widths = tuple(sorted({int(w) for w in widths}, reverse=True))
        self._maps = {}
        self.compiled = bool(use_compiler)
        for w in self.widths:
            # the loop over the batch is generated C too (no per-problem dispatch)
            mapped = fun.map(w, 'serial')
            zs, ps = ca.MX.sym('z', self.nz, w), ca.MX.sym('p', self.n_params, w)
            wrapped = ca.Function('%s_x%d' % (fun.name(), w), [zs, ps], mapped(zs, ps))
            compiled = compile_fast(wrapped) if use_compiler else None
            self.compiled = self.compiled and compiled is not None
            self._maps[w] = compiled if compiled is not None else fun.map(w)
        # zero-copy calls (codegen.BufferedFunction)
        self._buffers = None
        if buffered and hasattr(ca.Function, 'buffer'):
            self._buffers = {w: BufferedFunction(f) for w, f in self._maps.items()}

    def _plan(self, n):
        """Split n problems into map calls: widest maps that fit, then padding <= 25 %."""
        plan, start = [], 0
        while start < n:
            rest = n - start
            fits = [w for w in self.widths if w >= rest and w - rest <= max(0.25 * w, 4)]
            if fits:
                plan.append((min(fits), start, n))
                break
            w = max([w for w in self.widths if w <= rest] or [self.widths[-1]])
            plan.append((w, start, min(n, start + w)))
            start += w
        return plan

    def __call__(self, z, p):
        """
        Evaluate J and its gradient for a batch.

        Parameters
        ----------
        z : numpy.ndarray, shape (N, nz)
            Decision vectors.
        p : numpy.ndarray, shape (N, np)
            Parameter rows (x0, c, w_p, w_v), as ``CubicOCP.params_vector``.

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            J (N,) and g (N, nz).

        """
        n = z.shape[0]
        j = np.empty(n)
        g = np.empty((n, self.nz))
        if self._buffers is not None:
            for w, a, b in self._plan(n):
                ins, outs, trigger = self._buffers[w].arrays()
                zb, pb = ins[0].reshape(w, self.nz), ins[1].reshape(w, self.n_params)
                jb, gb = outs[0], outs[1].reshape(w, self.nz)
                zb[:b - a], pb[:b - a] = z[a:b], p[a:b]
                zb[b - a:], pb[b - a:] = z[b - 1], p[b - 1]
                trigger()
                j[a:b], g[a:b] = jb[:b - a], gb[:b - a]
            return j, g
        for w, a, b in self._plan(n):
            zc, pc = z[a:b], p[a:b]
            if b - a < w:
                zc = np.vstack([zc, np.repeat(zc[-1:], w - (b - a), axis=0)])
                pc = np.vstack([pc, np.repeat(pc[-1:], w - (b - a), axis=0)])
            jc, gc = self._maps[w](zc.T, pc.T)
            j[a:b] = np.asarray(jc).ravel()[:b - a]
            g[a:b] = np.asarray(gc).T[:b - a]
        return j, g


def modified_hessian(h, floor=1e-10):
    """
    Return positive definite versions of Hessians: eigenvalues replaced by their moduli.

    Parameters
    ----------
    h : numpy.ndarray, shape (N, n, n)
        Hessians (symmetrised here).
    floor : float
        Smallest eigenvalue kept, relative to the largest modulus.

    Returns
    -------
    numpy.ndarray, shape (N, n, n)
        V max(|Lambda|, floor max|Lambda|) V^T, the matrix of the Newton steps of
        ``CubicOCP._minimise_rows`` without damping.

    """
    hs = 0.5 * (h + np.swapaxes(h, 1, 2))
    eig, vec = np.linalg.eigh(hs)
    scale = np.maximum(np.max(np.abs(eig), axis=1, keepdims=True), 1e-12)
    lam = np.maximum(np.abs(eig), floor * scale)
    return np.einsum('nij,nj,nkj->nik', vec, lam, vec)


class ChordNewton:
    """
    Two chord-Newton steps per problem with an inherited Hessian and an error estimate.

    Parameters
    ----------
    ocp : CubicOCP
        The problem (box ``z_lower``, ``z_upper``; path bounds ``path``, ``qd_bound``).
    gradient : BatchGradient
        Batch gradient of the problem's objective.
    rho_max : float
        Largest accepted contraction rate |d1| / |d0|.
    ztol : float
        Largest accepted error estimate rho / (1 - rho) |d1| (inf-norm in z: rad, rad/s,
        log s).
    state_tol : float
        Largest accepted error estimate of the planned state at ``dt`` (inf-norm; rad,
        rad/s): the part of the plan the transition of eq. (4.4) applies.
    kkt_tol : float
        Largest accepted estimate rho |P g(z_j)| of the projected gradient after the last
        step, relative to max(1, |J|) (the first-order optimality of eq. (4.3)).
    max_first_step : float
        Largest accepted first step |d0| (inf-norm); larger ones are not local corrections.
        0.5 (was 2.0): at the end of a reach at 7 Hz (tf near its bound, below dt, joint
        speeds ~2 rad/s) the first step of most particles jumps by ~1 rad in a final angle
        and the iteration then climbs; stopped at once, they go to the donor tier, which
        solves them. 5000 particles at 7 Hz: step p99 208-219 -> 190-199 ms, median the
        same (0.3 stops too many: median 139 ms).
    descent_tol : float
        Largest accepted increase of J over the start's (or ``j_max``), relative to
        max(1, |J|): the descent test that rejects other, worse KKT points.
    give_up : float
        A problem whose iterate (after the first step) has J more than ``give_up``
        max(1, |J_max|) above its cap is stopped and left to the next tier: undamped steps
        that climbed that far (e.g. late in a reach at 7 Hz, where the plan's tf is below
        dt and tf sits at its bound) do not come back below the cap, and running them to
        ``steps`` gradients cost a quarter of the chord tier's time on such frames.
    fused : bool
        Run the whole iteration of every problem in generated C (:class:`ChordDriver`:
        the gradient, the step logic of :class:`ChordStep` and the acceptance tests, one
        call per batch) instead of numpy; falls back to numpy without a C compiler. Same
        iterates up to rounding of the linear solve (about 1e-14), same acceptance
        tests.

    """

    def __init__(self, ocp, gradient, rho_max=0.5, ztol=1e-3, state_tol=1e-6, kkt_tol=1e-5,
                 max_first_step=0.5, descent_tol=1e-9, give_up=1.0, fused=True):
        self.ocp = ocp
        self.gradient = gradient
        self.nz = int(ocp.nz)
        self.nq = int(ocp.nq)
        self.lower = np.asarray(ocp.z_lower, dtype=float)
        self.upper = np.asarray(ocp.z_upper, dtype=float)
        self.rho_max = float(rho_max)
        self.ztol = float(ztol)
        self.state_tol = float(state_tol)
        self.kkt_tol = float(kkt_tol)
        self.max_first_step = float(max_first_step)
        self.descent_tol = float(descent_tol)
        self.give_up = float(give_up)
        self.fused = None
        if fused and getattr(gradient, 'function', None) is not None:
            # generated C, compiled once per arm and cached on disk (None: no compiler)
            driver = ChordDriver(gradient.function, ChordStep(self.nq), int(ocp.n_params))
            self.fused = driver if driver.compiled else None

    def _step(self, z, g, hm):
        """Projected chord step: variables at a bound with an outward gradient are held."""
        tol = 1e-12 * np.maximum(1.0, np.abs(z))
        fixed = (((z <= self.lower + tol) & (g > 0.0))
                 | ((z >= self.upper - tol) & (g < 0.0)))
        free = (~fixed).astype(float)
        a = hm * free[:, :, None] * free[:, None, :]
        idx = np.arange(self.nz)
        a[:, idx, idx] += 1.0 - free
        d = -np.linalg.solve(a, (g * free)[:, :, None])[:, :, 0]
        trial = np.clip(z + d, self.lower, self.upper)
        return trial, trial - z, g * free

    def path_violation(self, z, x0):
        """Largest violation of the interior path bounds (see :func:`path_violation`)."""
        return path_violation(self.ocp, z, x0)

    def _gave_up(self, jv, cap):
        """Flag iterates more than ``give_up`` max(1, |cap|) above the cap (another basin)."""
        return jv > cap + self.give_up * np.maximum(1.0, np.abs(cap))

    def _states(self, x0, z, dt):
        return self.ocp.state_at(x0, z, float(dt))

    def solve(self, z0, p, hm, x0, dt, steps=4, j_max=None):
        """
        Chord / quasi-Newton steps from ``z0`` for every problem, with the error estimate.

        Each iteration evaluates the exact gradient g_j at z_j, updates the Newton matrix
        by the BFGS formula with the secant pair (z_j - z_j-1, g_j - g_j-1) when its
        curvature is positive, and steps d_j = -H~^-1 g_j (projected). From the second
        iteration on, rho = |d_j| / |d_j-1| and the change of the planned state at ``dt``
        made by d_j, scaled by rho / (1 - rho), estimate the remaining errors, and rho |P g_j|
        the projected gradient after the step; a problem stops when the three estimates are
        below their tolerances. Without a line search the iteration may climb: a full step
        clipped to the box can land near another KKT point of the box-constrained problem
        (on the demo bags: all four final joint angles at their bounds, J hundreds above
        the warm start's), to which the projected iteration then converges, and the three
        local estimates cannot tell it from the optimum the Newton tier, a descent method,
        reaches. A solution is therefore accepted only if it is no worse than the start the
        Newton tier would descend from: J(z_j) <= ``j_max`` (the objective at ``z0``
        unless given), J at the last evaluated iterate (the final step d_j, a descent
        direction of H~, lowers J further to second order).

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Warm starts (the shifted previous plans).
        p : numpy.ndarray, shape (N, np)
            Parameter rows (x0, c, w_p, w_v).
        hm : numpy.ndarray, shape (N, nz, nz)
            Positive definite Newton matrices (:func:`modified_hessian`).
        x0 : numpy.ndarray, shape (N, 2 nq)
            Start states.
        dt : float
            Sampling interval (s): the state test is on the planned state at ``dt``.
        steps : int
            Gradient evaluations at most (at least 2).
        j_max : numpy.ndarray, shape (N,), optional
            Largest accepted objective per problem (default: J at ``z0``); pass J at the
            particle's own warm start when ``z0`` is borrowed from another particle.

        Returns
        -------
        z : numpy.ndarray, shape (N, nz)
            Final iterates.
        ok : numpy.ndarray of bool, shape (N,)
            Accepted: finite, contraction below ``rho_max``, error estimates below
            ``ztol``, ``state_tol`` and ``kkt_tol``, first step below ``max_first_step``,
            objective at most ``j_max`` (descent), path bounds met.
        hm : numpy.ndarray, shape (N, nz, nz)
            Updated Newton matrices.
        error : numpy.ndarray, shape (N,)
            Error estimates of the planned state at ``dt`` (inf-norm; inf where none).
        evaluations : int
            Gradient evaluations spent (problem-wise).

        """
        if self.fused is not None:
            return self._solve_fused(z0, p, hm, x0, dt, steps, j_max)
        return self.solve_numpy(z0, p, hm, x0, dt, steps, j_max)

    def solve_numpy(self, z0, p, hm, x0, dt, steps=4, j_max=None):
        """
        Run :meth:`solve` with the step logic in numpy (the reference implementation).

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Warm starts.
        p : numpy.ndarray, shape (N, np)
            Parameter rows.
        hm : numpy.ndarray, shape (N, nz, nz)
            Newton matrices.
        x0 : numpy.ndarray, shape (N, 2 nq)
            Start states.
        dt : float
            Sampling interval (s).
        steps : int
            Gradient evaluations at most.
        j_max : numpy.ndarray, shape (N,), optional
            Largest accepted objective per problem.

        Returns
        -------
        tuple
            As :meth:`solve`.

        """
        z = np.clip(np.array(z0, dtype=float), self.lower, self.upper)
        hm = np.array(hm, dtype=float)
        n = z.shape[0]
        ok = np.zeros(n, dtype=bool)
        error = np.full(n, np.inf)
        j_cap = None if j_max is None else np.asarray(j_max, dtype=float).copy()
        active = np.arange(n)
        g_prev = z_prev = n_prev = None
        x_cur = None   # planned states at dt of the current iterates of the active set
        evaluations = 0
        for j in range(max(2, int(steps))):
            if active.size == 0:
                break
            za, pa, ha = z[active], p[active], hm[active]
            jv, g = self.gradient(za, pa)
            evaluations += active.size
            good = np.all(np.isfinite(g), axis=1)
            if j == 0 and j_cap is None:
                j_cap = np.where(np.isfinite(jv), jv, -np.inf)
            if j > 0:
                s_vec = za - z_prev
                y_vec = g - g_prev
                sy = np.sum(s_vec * y_vec, axis=1)
                hs = np.einsum('nij,nj->ni', ha, s_vec)
                shs = np.sum(s_vec * hs, axis=1)
                upd = (good & (sy > 1e-10 * np.linalg.norm(s_vec, axis=1)
                               * np.linalg.norm(y_vec, axis=1)) & (shs > 0.0))
                if np.any(upd):
                    ha[upd] += (y_vec[upd, :, None] * y_vec[upd, None, :] / sy[upd, None, None]
                                - hs[upd, :, None] * hs[upd, None, :] / shs[upd, None, None])
            z_new, d, gp = self._step(za, np.where(good[:, None], g, 0.0), ha)
            norm = np.max(np.abs(d), axis=1)
            keep = good & np.all(np.isfinite(z_new), axis=1) & np.all(np.isfinite(ha),
                                                                      axis=(1, 2))
            if j == 0:
                keep &= norm <= self.max_first_step
            else:
                with np.errstate(divide='ignore', invalid='ignore'):
                    rho = np.where(n_prev > 0.0, norm / n_prev,
                                   np.where(norm > 0.0, np.inf, 0.0))
                factor = np.where(rho < 1.0, rho / np.maximum(1.0 - rho, 1e-12), np.inf)
                x_new = self._states(x0[active], z_new, dt)
                change = np.max(np.abs(x_new - x_cur), axis=1)
                est = factor * change
                kkt = rho * np.max(np.abs(gp), axis=1)
                done = (keep & (rho <= self.rho_max) & (factor * norm <= self.ztol)
                        & (est <= self.state_tol)
                        & (kkt <= self.kkt_tol * np.maximum(1.0, np.abs(jv))))
                # converged, but uphill of the start: another KKT point than the Newton
                # tier's (J(z_j + d_j) <= J(z_j) to second order)
                cap = j_cap[active]
                climbed = ~(jv <= cap + self.descent_tol * np.maximum(1.0, np.abs(cap)))
                error[active] = np.where(np.isfinite(est), est, np.inf)
                ok[active[done & ~climbed]] = True
            z[active] = np.where(keep[:, None], z_new, za)
            hm[active] = ha
            if j > 0:
                keep &= ~done
                keep &= ~self._gave_up(jv, j_cap[active])
            if j == 0:
                x_new = self._states(x0[active], z_new, dt)
            active, g_prev, z_prev, n_prev = (active[keep], g[keep], za[keep], norm[keep])
            x_cur = x_new[keep]
        idx = np.flatnonzero(ok)
        if idx.size:
            ok[idx[self.path_violation(z[idx], x0[idx]) > 1e-5]] = False
        return z, ok, hm, error, evaluations

    def _solve_fused(self, z0, p, hm, x0, dt, steps, j_max):
        """Run :meth:`solve` in one :class:`ChordDriver` call."""
        driver = self.fused
        inp, nz = driver.step.inp, self.nz
        z = np.clip(np.array(z0, dtype=float), self.lower, self.upper)
        n = z.shape[0]
        rows = np.zeros((n, driver.step.n_in))
        rows[:, inp['z']] = z
        rows[:, inp['h']] = np.asarray(hm, dtype=float).reshape(n, -1)
        rows[:, inp['x0']] = x0
        if j_max is not None:
            rows[:, inp['cap'].start] = j_max
        const = np.r_[self.lower, self.upper, float(dt), 1.0, self.rho_max, self.ztol,
                      self.state_tol, self.kkt_tol, self.max_first_step, self.descent_tol]
        z, h, ok, error, evaluations = driver(rows, p, const, max(2, int(steps)),
                                              self.give_up, j_max is not None)
        idx = np.flatnonzero(ok)
        if idx.size:
            ok[idx[self.path_violation(z[idx], x0[idx]) > 1e-5]] = False
        return z, ok, h.reshape(n, nz, nz), error, evaluations


def _chord_step_layout(nz, nq):
    """Rows of the packed input and output columns of the fused chord step."""
    n_x = 2 * nq
    inputs = (('z', nz), ('h', nz * nz), ('g', nz), ('j', 1), ('g_bad', 1), ('j_nan', 1),
              ('z_prev', nz), ('g_prev', nz), ('n_prev', 1), ('x_cur', n_x), ('x0', n_x),
              ('cap', 1))
    outputs = inputs + (('keep', 1), ('done', 1), ('descent', 1), ('est', 1))

    def offsets(rows):
        out, start = {}, 0
        for name, size in rows:
            out[name] = slice(start, start + size)
            start += size
        return out, start
    return offsets(inputs), offsets(outputs)


class ChordStep:
    """
    One iteration of :meth:`ChordNewton.solve` after the gradient, as a CasADi function.

    Per problem, with the gradient g_j and J_j at z_j already evaluated: the BFGS update of
    H~ with the secant pair (z_j - z_j-1, g_j - g_j-1) where its curvature is positive, the
    projected chord step d_j = -H~^-1 P g_j clipped to the box of z, the planned state at
    ``dt`` of z_j + d_j (eq. (4.4), the cubic of sec. 2.1.1), the contraction rate
    rho = |d_j| / |d_j-1|, the error estimates rho / (1 - rho) |d_j| and
    rho / (1 - rho) |x(z_j + d_j) - x(z_j)|, the projected-gradient estimate rho |P g_j|
    relative to max(1, |J|) (eq. (4.3)) and the descent test J_j <= J_max. The arithmetic is
    that of the numpy iteration; ``function`` maps the packed column of ``inp`` and the
    constants to the packed column of ``out`` (the next iteration's column, then the
    flags) and depends on the number of joints only. :class:`ChordDriver` generates C for it.

    Parameters
    ----------
    nq : int
        Number of joints (nz = 2 nq + 1).

    """

    def __init__(self, nq):
        self.nq = int(nq)
        self.nz = 2 * self.nq + 1
        nz, nq = self.nz, self.nq
        (self.inp, self.n_in), (self.out, self.n_out) = _chord_step_layout(nz, nq)
        col = ca.SX.sym('col', self.n_in)
        # constants: box, dt, first iteration flag, rho_max, ztol, state_tol, kkt_tol,
        # max_first_step, descent_tol
        const = ca.SX.sym('const', 2 * nz + 8)
        lo, hi = const[:nz], const[nz:2 * nz]
        dt, first, rho_max, ztol, state_tol, kkt_tol, max_first, descent_tol = (
            const[2 * nz + k] for k in range(8))
        v = {name: col[sl] for name, sl in self.inp.items()}
        # h is packed row-major (numpy), CasADi reshapes column-major
        z, g, jv, h = v['z'], v['g'], v['j'][0], ca.reshape(v['h'], nz, nz).T
        good = 1 - v['g_bad'][0]   # the caller zeroes a non-finite gradient
        # BFGS update (eq. of ChordNewton.solve), skipped on the first iteration
        s_vec = z - v['z_prev']
        y_vec = g - v['g_prev']
        sy = ca.dot(s_vec, y_vec)
        hs = ca.mtimes(h, s_vec)
        shs = ca.dot(s_vec, hs)
        upd = ca.logic_and(ca.logic_and(ca.logic_and(1 - first, good),
                                        sy > 1e-10 * ca.norm_2(s_vec) * ca.norm_2(y_vec)),
                           shs > 0.0)
        h_new = ca.if_else(upd, h + (ca.mtimes(y_vec, y_vec.T) / sy
                                     - ca.mtimes(hs, hs.T) / shs), h)
        # projected step (ChordNewton._step)
        tol = 1e-12 * ca.fmax(1.0, ca.fabs(z))
        fixed = ca.logic_or(ca.logic_and(z <= lo + tol, g > 0.0),
                            ca.logic_and(z >= hi - tol, g < 0.0))
        free = 1 - fixed
        a = h_new * ca.mtimes(free, free.T) + ca.diag(1 - free)
        gp = g * free
        d = -cholesky_solve(a, gp)
        trial = ca.fmin(ca.fmax(z + d, lo), hi)
        d = trial - z
        norm = ca.mmax(ca.fabs(d))
        keep = ca.if_else(first, norm <= max_first, 1)
        rho = ca.if_else(v['n_prev'][0] > 0.0, norm / v['n_prev'][0],
                         ca.if_else(norm > 0.0, ca.inf, 0.0))
        factor = ca.if_else(rho < 1.0, rho / ca.fmax(1.0 - rho, 1e-12), ca.inf)
        x_new = self._state_at(v['x0'], trial, dt)
        change = ca.mmax(ca.fabs(x_new - v['x_cur']))
        est = factor * change
        kkt = rho * ca.mmax(ca.fabs(gp))
        done = ca.logic_and(ca.logic_and(ca.logic_and(rho <= rho_max, factor * norm <= ztol),
                                         est <= state_tol),
                            kkt <= kkt_tol * ca.fmax(1.0, ca.fabs(jv)))
        done = ca.logic_and(ca.logic_and(1 - first, done), 1 - v['j_nan'][0])
        cap = v['cap'][0]
        descent = jv <= cap + descent_tol * ca.fmax(1.0, ca.fabs(cap))
        # the next iteration's column (same layout), then the flags
        out = ca.vertcat(trial, ca.vec(h_new.T), g, v['j'], v['g_bad'], v['j_nan'], z, g,
                         norm, x_new, v['x0'], v['cap'], ca.logic_and(keep, good), done,
                         descent, est)
        self.function = ca.Function('ocr_chord_step_%d' % nq, [col, const], [out])

    def _state_at(self, x0, z, dt):
        """Planned state at dt (``CubicOCP.state_at``, clipped to tf) in SX."""
        nq = self.nq
        tf = ca.exp(z[-1])
        q0, qd0 = x0[:nq], x0[nq:]
        v0 = qd0 * tf
        v1 = z[nq:2 * nq] * tf
        dq = z[:nq] - q0
        b2 = 3.0 * dq - 2.0 * v0 - v1
        b3 = -2.0 * dq + v0 + v1
        s = ca.fmin(ca.fmax(dt / tf, 0.0), 1.0)
        q = q0 + s * (v0 + s * (b2 + s * b3))
        qd = (v0 + s * (2.0 * b2 + 3.0 * s * b3)) / tf
        return ca.vertcat(q, qd)


_DRIVER_C = r"""
/* ChordNewton.solve, per problem: gradient, ChordStep, acceptance (policy.ChordDriver) */
#include <stdlib.h>
#include <string.h>

CASADI_SYMBOL_EXPORT int ocr_chord_solve(casadi_int n, casadi_int steps,
                                         const casadi_real *p, casadi_real *rows,
                                         const casadi_real *cnst_in, casadi_real give_up,
                                         casadi_int has_cap, casadi_real *z_out,
                                         casadi_real *h_out, casadi_real *info) {
  casadi_int sz_arg, sz_res, sz_iw, sz_w, a2, r2, iw2, w2, i, j, k;
  casadi_real out[N_OUT], cnst[N_CONST], g[NZ], jv;
  GRAD_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w);
  STEP_WORK(&a2, &r2, &iw2, &w2);
  if (a2 > sz_arg) sz_arg = a2;
  if (r2 > sz_res) sz_res = r2;
  if (iw2 > sz_iw) sz_iw = iw2;
  if (w2 > sz_w) sz_w = w2;
  const casadi_real **arg = malloc(sizeof(*arg) * (sz_arg + 2));
  casadi_real **res = malloc(sizeof(*res) * (sz_res + 2));
  casadi_int *iw = malloc(sizeof(*iw) * (sz_iw + 1));
  casadi_real *w = malloc(sizeof(*w) * (sz_w + 1));
  if (!arg || !res || !iw || !w) {
    free(arg); free(res); free(iw); free(w);
    return 1;
  }
  memcpy(cnst, cnst_in, sizeof(cnst));
  for (i = 0; i < n; ++i) {
    casadi_real *col = rows + i * N_IN;
    const casadi_real *pi = p + i * NP;
    casadi_real cap = col[CAP], err = INFINITY;
    int ok = 0, go = 1, keep = 0;
    casadi_int evals = 0;
    for (j = 0; j < steps && go; ++j) {
      arg[0] = col + Z; arg[1] = pi; res[0] = &jv; res[1] = g;
      if (GRAD(arg, res, iw, w, 0)) {
        jv = NAN;
        for (k = 0; k < NZ; ++k) g[k] = NAN;
      }
      ++evals;
      int good = 1;
      for (k = 0; k < NZ; ++k) good = good && isfinite(g[k]);
      if (j == 0 && !has_cap) cap = isfinite(jv) ? jv : -INFINITY;
      for (k = 0; k < NZ; ++k) col[G + k] = good ? g[k] : 0.0;
      col[J] = jv; col[G_BAD] = !good; col[J_NAN] = isnan(jv); col[CAP] = cap;
      cnst[FIRST] = j == 0 ? 1.0 : 0.0;
      arg[0] = col; arg[1] = cnst; res[0] = out;
      STEP(arg, res, iw, w, 0);
      /* one finiteness test of z and H~: a sum is non-finite iff an entry is */
      casadi_real sum = 0.0;
      for (k = 0; k < N_FIN; ++k) sum += out[k];
      keep = out[KEEP] > 0.5 && isfinite(sum);
      if (j > 0) {
        int done = keep && out[DONE] > 0.5;
        err = isfinite(out[EST]) ? out[EST] : INFINITY;
        if (done && out[DESCENT] > 0.5) ok = 1;
        go = keep && !done && !(jv > cap + give_up * fmax(1.0, fabs(cap)));
      } else {
        go = keep;
      }
      if (go) memcpy(col, out, sizeof(casadi_real) * N_IN);
    }
    /* leaving: z_j+1 where the step was kept, else z_j; H~ as updated */
    const casadi_real *zs = (go || keep) ? (go ? col + Z : out + Z) : col + Z;
    const casadi_real *hs = go ? col + H : out + H;
    memcpy(z_out + i * NZ, zs, sizeof(casadi_real) * NZ);
    memcpy(h_out + i * NZ * NZ, hs, sizeof(casadi_real) * NZ * NZ);
    info[3 * i] = ok;
    info[3 * i + 1] = err;
    info[3 * i + 2] = (casadi_real) evals;
  }
  free(arg); free(res); free(iw); free(w);
  return 0;
}
"""


class ChordDriver:
    """
    The whole chord iteration of :meth:`ChordNewton.solve` in generated C, one call a batch.

    The C code of the problem's gradient (:attr:`BatchGradient.function`) and of the step
    (:attr:`ChordStep.function`) is generated into one file with a small hand-written loop:
    per problem, up to ``steps`` times, evaluate J and g at z_j, run the step, and apply
    the acceptance and stopping rules of :meth:`ChordNewton.solve_numpy`. Each problem's
    packed column stays in place through its iterations (the batched numpy/C alternation
    copied ~140 numbers a problem in and out of every compiled call and re-indexed the
    active set each iteration: 11.9 us a problem at 5000 particles, 7 Hz, against ~7 here).
    Compiled once per arm (the gradient depends on it) with the flags of
    :func:`compile_fast`, cached on disk, called through ctypes (which releases the GIL;
    the call allocates its own work arrays).

    Parameters
    ----------
    gradient : casadi.Function
        (z, p) -> (J, g) of one problem (SX).
    step : ChordStep
        The step function and its packed layout.
    n_params : int
        Length of a parameter row.

    """

    def __init__(self, gradient, step, n_params):
        self.step = step
        self.nz = step.nz
        self.n_params = int(n_params)
        inp, out = step.inp, step.out
        defines = {'GRAD': gradient.name(), 'STEP': step.function.name(),
                   'GRAD_WORK': gradient.name() + '_work',
                   'STEP_WORK': step.function.name() + '_work',
                   'N_IN': step.n_in, 'N_OUT': step.n_out, 'NZ': self.nz, 'NP': self.n_params,
                   'N_CONST': step.function.nnz_in(1), 'FIRST': 2 * self.nz + 1,
                   'N_FIN': self.nz + self.nz * self.nz,
                   'Z': inp['z'].start, 'H': inp['h'].start, 'G': inp['g'].start,
                   'J': inp['j'].start, 'G_BAD': inp['g_bad'].start,
                   'J_NAN': inp['j_nan'].start, 'CAP': inp['cap'].start,
                   'KEEP': out['keep'].start, 'DONE': out['done'].start,
                   'DESCENT': out['descent'].start, 'EST': out['est'].start}
        gen = ca.CodeGenerator('ocr_chord.c', {'with_header': False})
        gen.add(gradient)
        gen.add(step.function)
        source = (gen.dump() + ''.join('#define %s %s\n' % kv for kv in defines.items())
                  + _DRIVER_C)
        library = compile_fast_source('ocr_chord_' + gradient.name(), source)
        self._fun = None
        try:
            self._lib = ctypes.CDLL(library) if library is not None else None
        except OSError:
            self._lib = None
        self.compiled = self._lib is not None
        if self.compiled:
            fun = self._lib.ocr_chord_solve
            ptr = ctypes.POINTER(ctypes.c_double)
            fun.argtypes = [ctypes.c_longlong, ctypes.c_longlong, ptr, ptr, ptr,
                            ctypes.c_double, ctypes.c_longlong, ptr, ptr, ptr]
            fun.restype = ctypes.c_int
            self._fun = fun

    def __call__(self, rows, p, const, steps, give_up, has_cap):
        """
        Run the iteration on packed problem columns.

        Parameters
        ----------
        rows : numpy.ndarray, shape (N, n_in)
            One packed column per problem (``ChordStep.inp``: z, H~, x0 and, with
            ``has_cap``, the cap set; the rest zero); overwritten.
        p : numpy.ndarray, shape (N, n_params)
            Parameter rows.
        const : numpy.ndarray
            Constants of :class:`ChordStep` (box, dt, first-iteration flag, tolerances).
        steps : int
            Gradient evaluations at most.
        give_up : float
            ``ChordNewton.give_up``.
        has_cap : bool
            Whether ``rows`` carry the caps (else J at the start).

        Returns
        -------
        tuple
            z (N, nz), H~ (N, nz * nz), ok (N,) bool, error estimates (N,) and the
            number of gradient evaluations.

        """
        n = rows.shape[0]
        rows = np.ascontiguousarray(rows, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        const = np.ascontiguousarray(const, dtype=float)
        z, h, info = np.empty((n, self.nz)), np.empty((n, self.nz * self.nz)), np.empty((n, 3))
        ptr = ctypes.POINTER(ctypes.c_double)
        if n and self._fun(n, int(steps), p.ctypes.data_as(ptr), rows.ctypes.data_as(ptr),
                           const.ctypes.data_as(ptr), float(give_up), int(bool(has_cap)),
                           z.ctypes.data_as(ptr), h.ctypes.data_as(ptr),
                           info.ctypes.data_as(ptr)):
            raise MemoryError('the chord driver could not allocate its work arrays')
        return z, h, info[:, 0] > 0.5, info[:, 1], int(info[:, 2].sum())
