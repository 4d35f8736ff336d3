"""
The chord tier of the receding-horizon solves: chord-Newton steps with an inherited Hessian.

The receding-horizon problem of eq. (4.3) is time-invariant, so each mode has a stationary
policy u = pi_m(x): the solution z*(x0) of the cubic problem of sec. 2.1.1 (decision vector
z = (q_f, qd_f, log tf), :class:`ocr_nodes.core.ocp.cubic.CubicOCP`) depends smoothly on the
start state. Between two observations a particle moves by the planned state at ``dt`` plus
the process noise of eq. (4.6); its previous plan shifted by ``dt`` (``CubicOCP.shift``) is
the optimal plan of the noise-free part, so the new solution is a small correction of it.

That correction is computed by chord (simplified Newton) iterations (:class:`ChordNewton`)

    z_{j+1} = z_j - H~^-1 g(z_j),

with g the exact gradient of the objective J of eq. (2.3) at the particle's own start state
and H~ the (eigenvalue-modified, positive definite) Hessian of the particle's lineage,
evaluated at an earlier converged plan, BFGS-updated by every later solve and carried
through resampling with the particle. A gradient costs about an eighth of a Hessian, and a
stale H~ changes only the rate, not the fixed point: the iteration stops only where the
projected gradient vanishes, i.e. at a KKT point of the box-constrained problem. Two
gradient evaluations give two steps d0, d1, the observed contraction rate rho = |d1| / |d0|
and the error estimate of the final iterate z2 = z1 + d1,

    |z2 - z*| <= rho / (1 - rho) |d1|    (linear convergence at rate rho).

A particle is accepted when rho is below ``rho_max``, the error estimates of z (1e-3), of
the planned state at ``dt`` (1e-6) and of the projected gradient (1e-5 relative to J) are
met, and J is not above its value at the particle's own warm start (the descent test: the
steps have no line search and can jump to another KKT point, such as the corner of the joint
box, that the Newton tier, a descent method from the same warm start, never reaches). The
whole iteration of every particle runs in generated C
(:class:`~ocr_nodes.core.recognition.tiers.chord_driver.ChordDriver`, one call per batch),
with :meth:`ChordNewton.solve_numpy` as the numpy reference. Batch gradients alone
(:class:`BatchGradient`) are one compiled mapped call, through ``casadi.Function.buffer``
on preallocated arrays, since converting numpy arrays to and from ``DM`` costs about 55 ns
per number.

:class:`ChordTier` runs the iteration from four kinds of start, each under the descent test
against the particle's own warm start:

1. own plan: a particle whose lineage has a plan for the same mode and an H~ starts from
   that plan shifted by ``dt``;
2. donor: a particle entering a mode, or one whose chord was rejected, starts from the plan
   and H~ of the nearest particle accepted in that mode in this step
   (:func:`nearest_donors`);
3. representatives: those still open are far from every particle solved in the mode
   (typically they enter it from another mode's part of the state cloud). Per mode, one in
   ``cluster_size`` of them, chosen by farthest-point sampling
   (:func:`farthest_point_representatives`), is solved by the Newton tier from the better
   of its own and its borrowed start; the others start from their nearest representative's
   plan with its exact Hessian, a start in their own part of the cloud;
4. fresh Hessian: the rest start from their borrowed start (else their own) with an exact
   Hessian there.

Particles still open go to the next tier. After the last tier, every particle the chord
tier did not accept gets a fresh H~ at its plan (:meth:`ChordTier.finish`).
"""
import math

import casadi as ca
import numpy as np
from ocr_nodes.core.codegen import BufferedFunction, compile_fast
from ocr_nodes.core.ocp.path_bounds import path_check, path_violation
from ocr_nodes.core.recognition.tiers.base import SolverTier
from ocr_nodes.core.recognition.tiers.chord_driver import ChordDriver, ChordStep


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
        if getattr(ocp, 'path_family', 'joint') != 'joint':
            tag += '_' + ocp.path_family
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
    Chord / quasi-Newton iterations per problem from an inherited Hessian, with error estimates.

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
        At the end of a reach at 7 Hz (tf near its bound, below dt, joint speeds ~2 rad/s)
        the first step of most particles jumps by ~1 rad in a final angle and the iteration
        then climbs; stopped at once, they go to the chord tier's donor stage, which
        solves them. A smaller bound also stops good corrections.
    descent_tol : float
        Largest accepted increase of J over the start's (or ``j_max``), relative to
        max(1, |J|): the descent test that rejects other, worse KKT points.
    give_up : float
        A problem whose iterate (after the first step) has J more than ``give_up``
        max(1, |J_max|) above its cap is stopped and left to the next tier: undamped steps
        that climbed that far (e.g. late in a reach at 7 Hz, where the plan's tf is below
        dt and tf sits at its bound) do not come back below the cap, so running them to
        ``steps`` gradients would only cost time.
    fused : bool
        Run the whole iteration of every problem in generated C
        (:class:`~ocr_nodes.core.recognition.tiers.chord_driver.ChordDriver`: the gradient,
        the step logic of ``ChordStep`` and the acceptance tests, one
        call per batch) instead of numpy; falls back to numpy without a C compiler. Same
        iterates up to rounding of the linear solve (about 1e-14), same acceptance
        tests.
    threads : int
        Threads of the fused iteration (``ChordDriver``; same results).

    """

    def __init__(self, ocp, gradient, rho_max=0.5, ztol=1e-3, state_tol=1e-6, kkt_tol=1e-5,
                 max_first_step=0.5, descent_tol=1e-9, give_up=1.0, fused=True, threads=1):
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
            # the hand-written lane step of _STEP_C plans on the joints' cubic; another
            # family's planned state is generated from its SX (ChordStep.function)
            joint = getattr(ocp, 'path_family', 'joint') == 'joint'
            step = (ChordStep(self.nq) if joint else
                    ChordStep(self.nq, ocp.state_at_sx, '_' + ocp.path_family))
            driver = ChordDriver(gradient.function, step, int(ocp.n_params),
                                 path=path_check(ocp), hand_step=joint, threads=threads)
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
        z = np.clip(np.asarray(z0, dtype=float), self.lower, self.upper)
        n = z.shape[0]
        cap = None if j_max is None else np.broadcast_to(np.asarray(j_max, dtype=float), (n,))
        # (np.r_ costs ~30 us a call here, np.concatenate ~2)
        const = np.concatenate((self.lower, self.upper, (
            float(dt), 1.0, self.rho_max, self.ztol, self.state_tol, self.kkt_tol,
            self.max_first_step, self.descent_tol)))
        z, h, ok, error, evaluations = driver(z, hm, x0, cap, p, const, max(2, int(steps)),
                                              self.give_up)
        idx = np.flatnonzero(ok)
        if idx.size and not driver.has_path:
            ok[idx[self.path_violation(z[idx], x0[idx]) > 1e-5]] = False
        return z, ok, h.reshape(n, self.nz, self.nz), error, evaluations


def nearest_donors(x0, modes, solved, index, scale, max_donors=1024):
    """
    Nearest solved particle of the same mode for each particle of ``index``.

    Parameters
    ----------
    x0 : numpy.ndarray, shape (N, 2 nq)
        Start states of all particles.
    modes : numpy.ndarray of int, shape (N,)
        Their modes.
    solved : numpy.ndarray of bool, shape (N,)
        Particles that may be donors.
    index : numpy.ndarray of int
        Particles that need a donor.
    scale : numpy.ndarray, shape (2 nq,)
        Weights of the state components in the Euclidean distance.
    max_donors : int
        Candidates per mode at most (evenly strided).

    Returns
    -------
    numpy.ndarray of int
        The donor (index into x0) of each entry of ``index``; -1 where its mode has none.

    """
    donor = np.full(index.size, -1, dtype=int)
    cand = np.flatnonzero(solved)
    if index.size == 0 or cand.size == 0:
        return donor
    cand_modes = modes[cand]
    counts = np.bincount(cand_modes)
    for mode in np.flatnonzero(counts > max_donors):     # evenly strided, per mode
        at = np.flatnonzero(cand_modes == mode)
        keep = np.ones(cand.size, dtype=bool)
        keep[at] = False
        keep[at[np.linspace(0, at.size - 1, max_donors).astype(int)]] = True
        cand, cand_modes = cand[keep], cand_modes[keep]
    row_modes = modes[index]
    if index.size * cand.size > _FUSED_DONOR_PAIRS:
        # many particles: one distance block per mode, not every mode's candidates per row
        xs = x0 * scale
        for mode in np.unique(row_modes):
            rows = np.flatnonzero(row_modes == mode)
            same = cand[cand_modes == mode]
            if same.size:
                donor[rows] = same[np.argmin(_squared_distances(xs[index[rows]], xs[same]),
                                             axis=1)]
        return donor
    # one block for all modes (a step's few open particles): the other modes' distances
    # are masked; the first nearest candidate wins ties, as in the per-mode blocks
    d2 = _squared_distances(x0[index] * scale, x0[cand] * scale)
    other = row_modes[:, None] != cand_modes[None, :]
    d2[other] = np.inf
    best = np.argmin(d2, axis=1)
    has = ~other[np.arange(index.size), best]
    donor[has] = cand[best[has]]
    return donor


#: above this many (particle, candidate) pairs :func:`nearest_donors` works mode by mode
_FUSED_DONOR_PAIRS = 1 << 18


def _squared_distances(a, b):
    """Return |a_i - b_j|^2, (len(a), len(b)), by the expansion |a|^2 + |b|^2 - 2 a.b."""
    return np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :] - 2.0 * a @ b.T


def farthest_point_representatives(x0, modes, index, size, scale):
    """
    Farthest-point representatives of particles, per mode, and the nearest one of each.

    Per mode, ``ceil(n / size)`` representatives of its ``n`` particles of ``index``: the
    first is the particle nearest the mode's mean, each next one the particle farthest from
    those chosen (every particle is then within the covering radius of one).

    Parameters
    ----------
    x0 : numpy.ndarray, shape (N, 2 nq)
        Start states of all particles.
    modes : numpy.ndarray of int, shape (N,)
        Their modes.
    index : numpy.ndarray of int
        Particles to cover.
    size : int
        Particles per representative.
    scale : numpy.ndarray, shape (2 nq,)
        Weights of the state components in the Euclidean distance.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        Representatives (indices into x0) and, per particle of x0, the index of its
        representative (-1 outside ``index``).

    """
    owner = np.full(x0.shape[0], -1, dtype=int)
    reps = []
    for mode in np.unique(modes[index]):
        rows = index[modes[index] == mode]
        xs = x0[rows] * scale
        k = int(math.ceil(rows.size / float(size)))
        chosen = [int(np.argmin(np.sum((xs - xs.mean(axis=0)) ** 2, axis=1)))]
        d2 = np.sum((xs - xs[chosen[0]]) ** 2, axis=1)
        nearest = np.zeros(rows.size, dtype=int)
        for j in range(1, k):
            far = int(np.argmax(d2))
            if d2[far] <= 0.0:
                break
            chosen.append(far)
            dn = np.sum((xs - xs[far]) ** 2, axis=1)
            closer = dn < d2
            nearest[closer] = j
            d2 = np.minimum(d2, dn)
        chosen = np.asarray(chosen)
        owner[rows] = rows[chosen[nearest]]
        reps.append(rows[chosen])
    return np.concatenate(reps), owner


class ChordTier(SolverTier):
    """
    The chord tier: :class:`ChordNewton` from own, donor, representative and fresh starts.

    Parameters
    ----------
    ocps : dict
        Action -> CubicOCP; one :class:`ChordNewton` (and its compiled gradient) each.
    steps : int
        Gradient evaluations per chord solve at most (at least 2: the error estimates
        compare two steps).
    newton : NewtonTier or None
        Solves the representatives (stage 3 of the module docstring); None leaves that
        stage out.
    ztol : float
        Largest accepted error estimate of a chord solution (inf-norm in z).
    state_tol : float
        Largest accepted error estimate of the planned state at ``dt`` of a chord solution
        (inf-norm; rad, rad/s). Tight: the filter's resampling amplifies differences of
        the predicted states, and at 1e-6 the mode posteriors of the fast filter follow the
        exact filter's (see ``ocr bench recognizer``).
    kkt_tol : float
        Largest accepted estimate of the projected gradient after a chord solution,
        relative to max(1, |J|).
    cluster_size : int
        Particles per representative among those no own or donor start reached; 0 leaves
        the representatives out.
    threads : int
        Threads of the chord solves of a batch (``ChordDriver``): lower wall time for one
        body per process on free cores, the same CPU time and results.

    """

    name = 'chord'

    def __init__(self, ocps, steps, newton=None, ztol=1e-3, state_tol=1e-6, kkt_tol=1e-5,
                 cluster_size=16, threads=1):
        if int(steps) < 2:
            raise ValueError('chord_steps must be >= 2 (got %s)' % steps)
        self.steps = int(steps)
        self.newton = newton
        self.cluster_size = int(cluster_size)
        self.solvers = {action: ChordNewton(ocp, BatchGradient(ocp), ztol=ztol,
                                            state_tol=state_tol, kkt_tol=kkt_tol,
                                            threads=threads)
                        for action, ocp in ocps.items()}
        # metric of the donor and representative searches: joint angles (rad) and a tenth of
        # the joint velocities (rad/s), the ratio of the process noise of eq. (4.6)
        self.metric = {action: np.r_[np.ones(ocp.nq), np.full(ocp.nq, 0.1)]
                       for action, ocp in ocps.items()}

    def solve(self, batch):
        """
        Run the four stages of the module docstring on the batch's open particles.

        Parameters
        ----------
        batch : ActionBatch
            Updated in place.

        """
        chord = self.solvers[batch.action]
        self._from_own_plans(batch, chord)
        # where each open particle goes on from: its own warm start, or a borrowed plan
        starts = batch.warm.copy()
        j_own = self._own_objectives(batch, chord)
        self._from_donors(batch, chord, starts, j_own)
        if self.newton is not None and self.cluster_size > 0:
            self._through_representatives(batch, chord, starts, j_own)
        self._from_fresh_hessians(batch, chord, starts, j_own)

    def finish(self, batch):
        """
        Give every plan the chord tier did not accept an H~: its modified exact Hessian.

        Parameters
        ----------
        batch : ActionBatch
            The solved batch; ``hess`` is updated (NaN where the Hessian is not finite).

        """
        rows = np.flatnonzero(batch.fresh & np.all(np.isfinite(batch.z), axis=1))
        if rows.size:
            _, _, h = batch.ocp.derivatives_rows(batch.z[rows], batch.params[rows])
            good = np.all(np.isfinite(h), axis=(1, 2))
            batch.hess[rows[good]] = modified_hessian(h[good])
            batch.hess[rows[~good]] = np.nan
            batch.counts['refreshed'] += rows.size

    def _try(self, batch, chord, rows, start, hess, j_max=None):
        """Chord solves of ``rows`` from ``start``; accept what passes; return the count."""
        z, ok, h, _, evaluations = chord.solve(start, batch.params[rows], hess, batch.x0[rows],
                                               batch.dt, self.steps, j_max)
        batch.counts['gradients'] += evaluations
        batch.accept(rows[ok], z[ok], h[ok])
        return int(np.count_nonzero(ok))

    def _from_own_plans(self, batch, chord):
        """Stage 1: the lineage's plan for the same mode, shifted, with its H~."""
        rows = np.flatnonzero(~batch.accepted & (batch.plan_mode == batch.modes)
                              & np.all(np.isfinite(batch.hess), axis=(1, 2)))
        if rows.size:
            batch.counts['chord'] += self._try(batch, chord, rows, batch.warm[rows],
                                               batch.hess[rows])

    def _own_objectives(self, batch, chord):
        """J at the own warm start of each open particle (inf elsewhere): the descent cap."""
        # a borrowed start must not lead above the particle's own warm start, where the Newton
        # tier would start its descent (saddles, worse optima)
        j_own = np.full(batch.size, np.inf)
        rows = batch.open_rows()
        if rows.size:
            j_own[rows] = chord.gradient(batch.warm[rows], batch.params[rows])[0]
            batch.counts['gradients'] += rows.size
        return j_own

    def _from_donors(self, batch, chord, starts, j_own):
        """Stage 2: the plan and H~ of the nearest particle accepted in the same mode."""
        rows = batch.open_rows()
        if not (rows.size and np.any(batch.accepted)):
            return
        donor = nearest_donors(batch.x0, batch.modes, batch.accepted, rows,
                               self.metric[batch.action])
        has = donor >= 0
        if np.any(has):
            rows, donor = rows[has], donor[has]
            starts[rows] = batch.z[donor]
            n_acc = self._try(batch, chord, rows, batch.z[donor], batch.hess[donor],
                              j_own[rows])
            batch.counts['chord'] += n_acc
            batch.counts['borrowed'] += n_acc

    def _through_representatives(self, batch, chord, starts, j_own):
        """Stage 3: Newton solves of farthest-point representatives, chords from their plans."""
        rows = batch.open_rows()
        if rows.size == 0:
            return
        reps, owner = farthest_point_representatives(batch.x0, batch.modes, rows,
                                                     self.cluster_size,
                                                     self.metric[batch.action])
        # the Newton tier starts from the better of the own and the borrowed start
        j_borrowed = np.full(reps.size, np.inf)
        moved = np.any(starts[reps] != batch.warm[reps], axis=1)
        if np.any(moved):
            j_borrowed[moved] = chord.gradient(starts[reps[moved]],
                                               batch.params[reps[moved]])[0]
            batch.counts['gradients'] += int(np.count_nonzero(moved))
        start = np.where((j_borrowed < j_own[reps])[:, None], starts[reps], batch.warm[reps])
        z_rep, solved = self.newton.iterate(batch, reps, start)
        # a representative's iterate is a start for its members (and for itself when the
        # Newton tier stopped short of its test) wherever it and its Hessian are finite
        usable = np.flatnonzero(np.all(np.isfinite(z_rep), axis=1))
        if usable.size == 0:
            return
        _, _, h = batch.ocp.derivatives_rows(z_rep[usable], batch.params[reps[usable]])
        batch.counts['refreshed'] += usable.size
        finite = np.all(np.isfinite(h), axis=(1, 2))
        usable, h = usable[finite], h[finite]
        source = reps[usable]
        z_rep, h_rep, solved = z_rep[usable], modified_hessian(h), solved[usable]
        batch.accept(source[solved], z_rep[solved], h_rep[solved])
        batch.counts['newton'] += int(np.count_nonzero(solved))
        slot = np.full(batch.size, -1)   # row of each source in z_rep
        slot[source] = np.arange(source.size)
        k = np.where(owner >= 0, slot[np.maximum(owner, 0)], -1)
        members = np.flatnonzero(~batch.accepted & (k >= 0))
        if members.size:
            k = k[members]
            starts[members] = z_rep[k]
            n_acc = self._try(batch, chord, members, z_rep[k], h_rep[k], j_own[members])
            batch.counts['chord'] += n_acc
            batch.counts['borrowed'] += n_acc

    def _from_fresh_hessians(self, batch, chord, starts, j_own):
        """Stage 4: one exact Hessian at the borrowed (else own) start, then chord steps."""
        rows = batch.open_rows()
        if rows.size == 0:
            return
        _, _, h = batch.ocp.derivatives_rows(starts[rows], batch.params[rows])
        good = np.all(np.isfinite(h), axis=(1, 2))
        rows, h = rows[good], h[good]
        batch.counts['refreshed'] += rows.size
        if rows.size:
            batch.counts['rescued'] += self._try(batch, chord, rows, starts[rows],
                                                 modified_hessian(h), j_own[rows])
