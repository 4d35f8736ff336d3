"""
The exact solver of the cubic problem: projected damped Newton in an augmented Lagrangian.

The problem (:class:`~ocr_nodes.core.ocp.cubic.CubicOCP`: decision vector z = (q_f, qd_f,
log tf), its compiled objective, gradient and Hessian, the box on z and the interior path
bounds of sec. 2.1.1) is apart from the method that solves it. :class:`ExactSolver` is
that method: a damped projected Newton method with the exact Hessian (eigenvalue-modified,
Levenberg-type damping, Armijo acceptance; variables at a bound of the box are held,
Bertsekas' projected Newton), inside a Powell-Hestenes-Rockafellar augmented-Lagrangian
loop for the interior-point bounds (:class:`~ocr_nodes.core.ocp.path_bounds.PathBounds`)
that costs nothing while they are inactive. A converged solution satisfies the KKT
conditions of the bounded problem. Every row of a batch is its own problem, with its own
iteration, damping, multipliers and penalty; only the evaluations are batched. This is the
solver of ch. 2 (multi-start solves from :mod:`~ocr_nodes.core.ocp.starts`) and the exact
tier of the recognizer's receding-horizon solves (eq. (4.3)). The same method runs in C
(:class:`~ocr_nodes.core.ocp.exact_driver.ExactDriver`, one call a batch) for a compiled
problem on the joints' cubics; the numpy methods here are its reference and the path
everywhere else.
"""
import time

import numpy as np
from ocr_nodes.core.ocp.starts import initial_guesses, random_starts


def _as_rows(a, n, width, name):
    """Broadcast an argument to (n, width) rows."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 1:
        if a.shape[0] != width:
            raise ValueError(f'{name} must have {width} entries, got {a.shape[0]}')
        return np.broadcast_to(a, (n, width))
    if a.shape != (n, width):
        raise ValueError(f'{name} must have shape ({n}, {width}), got {a.shape}')
    return a


class ExactSolver:
    """
    Augmented-Lagrangian projected Newton method for a :class:`CubicOCP`, batched by rows.

    Parameters
    ----------
    ocp : CubicOCP
        The problem.
    max_iter : int
        Newton iterations per inner solve (per start).
    gtol : float
        Convergence tolerance on the projected gradient, relative to max(1, |J|).
    fused : bool
        Solve in C (:class:`~ocr_nodes.core.ocp.exact_driver.ExactDriver`) where the
        problem allows (compiled, the joints' cubics); False keeps numpy (the reference).

    """

    def __init__(self, ocp, max_iter=100, gtol=1e-8, fused=True):
        self.ocp = ocp
        self.fused = bool(fused)
        self._driver = None
        self.max_iter = int(max_iter)
        self.gtol = float(gtol)
        #: augmented-Lagrangian outer iterations, constraint tolerance (rad, rad/s) and
        #: penalty parameter (initial, relative to max(1, |J|), and largest)
        self.max_outer = 12
        self.ctol = 1e-5
        self.rho0 = 100.0
        self.rho_max = 1e9
        #: projected-gradient level accepted when rounding stops any further decrease
        self.gtol_floor = 1e-5

    def driver(self):
        """
        Return the C driver of this solver, built on the first call (None: numpy).

        Returns
        -------
        ExactDriver or None
            None when ``fused`` is False or the problem has no compiled derivatives or
            plans on another family than the joints' cubics.

        """
        if not self.fused:
            return None
        if self._driver is None:
            from ocr_nodes.core.ocp.exact_driver import ExactDriver
            self._driver = ExactDriver(self.ocp, self)
        return self._driver if self._driver.compiled else None

    def minimise_rows(self, z, p, max_iter, aug=None):
        """
        Projected damped Newton on J(z) (+ an augmentation term) over the box on z, per row.

        Variables at a bound whose gradient points outwards are held fixed (Bertsekas'
        projected Newton); the step on the free variables uses the exact Hessian with its
        eigenvalues replaced by their absolute values (floored), plus a Levenberg damping
        mu raised on rejected steps; trial points are projected onto the box and accepted
        by an Armijo test. Each row is its own problem and follows its own iteration; the
        rows are only evaluated together (numpy on the batch, one compiled call per row).

        Parameters
        ----------
        z : numpy.ndarray
            (N, nz) starting points (projected onto the box).
        p : numpy.ndarray
            (N, n_params) parameter rows (:meth:`CubicOCP.params_vector`).
        max_iter : int
            Iteration limit.
        aug : callable, optional
            ``aug(rows, z, derivatives)`` -> values (n,) or (values, gradients (n, nz),
            Hessians (n, nz, nz)) for the problems ``rows`` (indices into the N) at the
            points ``z`` (n, nz), added to J (the path-bound term of :class:`PathBounds`).

        Returns
        -------
        tuple
            (z (N, nz), kkt (N,), iterations (N,), status (N,) of str); status
            'converged' when the projected gradient is below ``gtol * max(1, |J|)`` and
            the reduced Hessian has no negative curvature.

        """
        ocp = self.ocp
        n, nz = z.shape[0], ocp.nz

        def evaluate(rows, zz):
            if rows.size == 0:
                return (np.zeros(0), np.zeros((0, nz)), np.zeros((0, nz, nz)),
                        np.zeros(0, dtype=bool))
            j, g, h = ocp.derivatives_rows(zz, p[rows])
            if aug is not None:
                ja, ga, ha = aug(rows, zz, True)
                j, g, h = j + ja, g + ga, h + ha
            finite = (np.isfinite(j) & np.all(np.isfinite(g), axis=1)
                      & np.all(np.isfinite(h), axis=(1, 2)))
            return j, g, h, finite

        def value(rows, zz):
            j = ocp.objective_rows(zz, p[rows])
            return j + aug(rows, zz, False) if aug is not None else j

        z = ocp.clip(np.array(z, dtype=float, copy=True))
        kkt = np.full(n, np.inf)
        iters = np.zeros(n, dtype=int)
        status = np.full(n, f'iteration limit ({max_iter}) reached', dtype=object)
        rows = np.arange(n)
        j, g, h, finite = evaluate(rows, z)
        status[~finite] = 'non-finite objective at the initial guess'
        active = rows[finite]
        j, g, h = j[finite], g[finite], h[finite]
        mu = np.zeros(active.size)
        for it in range(1, max_iter + 1):
            if active.size == 0:
                break
            za = z[active]
            gp = ocp._project(za, g)
            kkt[active] = np.max(np.abs(gp), axis=1)
            iters[active] = it - 1
            free = (gp != 0.0) | (g == 0.0)
            # the free block: fixed rows and columns zeroed (their eigenvalues are 0, which
            # changes neither the scale nor the negative-curvature test)
            mask = free.astype(float)
            hf = 0.5 * (h + np.swapaxes(h, 1, 2)) * mask[:, :, None] * mask[:, None, :]
            eig, vec = np.linalg.eigh(hf)
            scale = np.maximum(np.max(np.abs(eig), axis=1), 1e-12)
            small = kkt[active] <= self.gtol * np.maximum(1.0, np.abs(j))
            saddle = small & (eig[:, 0] < -1e-6 * scale)
            stop = ~np.any(free, axis=1) | small
            status[active[stop]] = 'converged'
            status[active[saddle]] = 'saddle point (negative curvature)'
            go = ~stop
            active, za, j, g, h, gp, free = (active[go], za[go], j[go], g[go], h[go], gp[go],
                                             free[go])
            eig, vec, scale, mu = eig[go], vec[go], scale[go], mu[go]
            proj = np.einsum('nij,ni->nj', vec, gp)
            trial_z = za.copy()
            pending = np.ones(active.size, dtype=bool)
            ended = np.zeros(active.size, dtype=bool)   # left the iteration (no step)
            while np.any(pending):
                k = np.flatnonzero(pending)
                modified = np.maximum(np.abs(eig[k]), 1e-10 * scale[k, None]) + mu[k, None]
                d = -np.einsum('nij,nj->ni', vec[k], proj[k] / modified)
                d[~free[k]] = 0.0
                trial = ocp.clip(za[k] + d)
                step = trial - za[k]
                slope = np.sum(g[k] * step, axis=1)
                predicted = -(slope + 0.5 * np.einsum('ni,nij,nj->n', step, h[k], step))
                j_trial = value(active[k], trial)
                ok = np.isfinite(j_trial) & (j_trial < j[k] + 1e-4 * np.minimum(slope, 0.0))
                trial_z[k[ok]] = trial[ok]
                pending[k[ok]] = False
                k, predicted = k[~ok], predicted[~ok]
                # no decrease is resolvable in floating point any more
                stuck = ((np.abs(predicted) <= 1e-13 * np.maximum(1.0, np.abs(j[k])))
                         | (mu[k] > 1e10 * scale[k]))
                done = k[stuck]
                flat = kkt[active[done]] <= self.gtol_floor * np.maximum(1.0, np.abs(j[done]))
                status[active[done]] = np.where(flat, 'converged', 'line search failed')
                iters[active[done]] = it
                pending[done] = False
                ended[done] = True
                grow = k[~stuck]
                mu[grow] = np.maximum(4.0 * mu[grow], 1e-4 * scale[grow])
            moved = ~ended
            active, mu, scale = active[moved], mu[moved], scale[moved]
            z[active] = trial_z[moved]
            iters[active] = it
            j, g, h, finite = evaluate(active, z[active])
            status[active[~finite]] = 'non-finite objective'
            kkt[active[~finite]] = np.inf
            active, j, g, h = active[finite], j[finite], g[finite], h[finite]
            mu, scale = mu[finite], scale[finite]
            mu = np.where(mu < 1e-6 * scale, 0.0, mu / 8.0)
        if active.size:
            kkt[active] = np.max(np.abs(ocp._project(z[active], g)), axis=1)
            iters[active] = max_iter
        return z, kkt, iters, status

    def solve_rows(self, z0, p, max_iter):
        """
        Augmented-Lagrangian outer loop around :meth:`minimise_rows` for the path bounds.

        Every row is its own problem with its own multipliers and penalty parameter (the
        PHR method: multipliers updated after each converged inner solve, the penalty
        multiplied by 10 when the violation has not fallen to a quarter); only the
        evaluations are batched. Runs in C where the solver has a :meth:`driver`, else
        :meth:`solve_rows_numpy`.

        Parameters
        ----------
        z0 : numpy.ndarray
            (N, nz) starting points.
        p : numpy.ndarray
            (N, n_params) parameter rows.
        max_iter : int
            Newton iterations per inner solve.

        Returns
        -------
        tuple
            (z (N, nz), J (N,), kkt (N,), iterations (N,), status (N,) of str,
            violation (N,)); J is the objective of eq. (2.3) without the augmentation, kkt
            the projected gradient of the Lagrangian and violation the largest bound
            violation on the grid (rad or rad/s).

        """
        p = np.atleast_2d(np.asarray(p, dtype=float))
        driver = self.driver()
        if driver is not None:
            return driver(z0, p, max_iter)
        return self.solve_rows_numpy(z0, p, max_iter)

    def solve_rows_numpy(self, z0, p, max_iter):
        """
        Run :meth:`solve_rows` in numpy (the reference of the C driver).

        Parameters
        ----------
        z0, p, max_iter
            As for :meth:`solve_rows`.

        Returns
        -------
        tuple
            As :meth:`solve_rows`.

        """
        ocp = self.ocp
        nq = ocp.nq
        p = np.atleast_2d(np.asarray(p, dtype=float))
        n = p.shape[0]
        if n == 1:
            return self._solve_one(np.asarray(z0, dtype=float).reshape(ocp.nz), p[0],
                                   max_iter)
        x0 = p[:, :2 * nq]
        bounds = ocp.path_bounds_for(x0)
        lam = np.zeros((n, 4, ocp.path.h1.shape[0], nq))
        z = ocp.clip(np.array(z0, dtype=float).reshape(n, ocp.nz))
        rho = self.rho0 * np.maximum(1.0, np.abs(ocp.objective_rows(z, p)))
        iters = np.zeros(n, dtype=int)
        kkt = np.full(n, np.inf)
        status = np.full(n, f'path bounds not met after {self.max_outer} outer iterations',
                         dtype=object)
        prev = np.full(n, np.inf)
        open_ = np.arange(n)
        for _ in range(self.max_outer):
            if open_.size == 0:
                break

            def aug(rows, zz, derivatives, sub=open_):
                out = [ocp.path.augmentation(zz[i], x0[r], [b[r] for b in bounds], lam[r],
                                             rho[r], derivatives)
                       for i, r in enumerate(sub[rows])]
                if not derivatives:
                    return np.array(out, dtype=float)
                return tuple(np.array(a) for a in zip(*out))

            zo, kkt[open_], it, st = self.minimise_rows(z[open_], p[open_], max_iter, aug)
            z[open_] = zo
            iters[open_] += it
            status[open_] = st
            open_ = open_[st == 'converged']
            if open_.size == 0:
                break
            c = ocp.path.constraints_rows(z[open_], x0[open_], *(b[open_] for b in bounds))
            violation = np.maximum(0.0, -np.min(c, axis=(1, 2, 3)))
            measure = np.max(np.abs(np.minimum(c, lam[open_] / rho[open_, None, None, None])),
                             axis=(1, 2, 3))
            lam[open_] = np.maximum(0.0, lam[open_] - rho[open_, None, None, None] * c)
            met = measure <= self.ctol
            grow = ~met & (violation > 0.25 * prev[open_]) & (rho[open_] < self.rho_max)
            rho[open_[grow]] *= 10.0
            prev[open_] = violation
            open_ = open_[~met]
        status[open_] = f'path bounds not met after {self.max_outer} outer iterations'
        c = ocp.path.constraints_rows(z, x0, *bounds)
        violation = np.maximum(0.0, -np.min(c, axis=(1, 2, 3)))
        for i in np.flatnonzero((status == 'converged') & (violation > self.ctol)):
            status[i] = f'path bounds violated by {violation[i]:.2e}'
        return z, ocp.objective_rows(z, p), kkt, iters, status, violation

    # ------------------------------------------------------------------ one problem
    # The same method as minimise_rows / solve_rows, written for a single row: a warm
    # solve of the inverse fit (ch. 3) is one problem, and the batch's masks and index
    # arrays cost more than its evaluations there. The tests hold the two to the same
    # iterates.
    def _minimise_one(self, z, p, max_iter, aug=None):
        """:meth:`minimise_rows` of one problem: (z (nz,), kkt, iterations, status)."""
        ocp = self.ocp
        inf = float('inf')

        def evaluate(zz):
            j, g, h = ocp._derivatives(zz, p)
            if aug is not None:
                ja, ga, ha = aug(zz, True)
                j, g, h = j + ja, g + ga, h + ha
            return j, g, h, bool(np.isfinite(j) and np.isfinite(g).all()
                                 and np.isfinite(h).all())

        def value(zz):
            j = ocp._objective(zz, p)
            return j + aug(zz, False) if aug is not None else j

        z = ocp.clip(np.array(z, dtype=float, copy=True))
        j, g, h, finite = evaluate(z)
        if not finite:
            return z, inf, 0, 'non-finite objective at the initial guess'
        mu = 0.0
        for it in range(1, max_iter + 1):
            gp = ocp._project(z, g)
            kkt = float(np.max(np.abs(gp)))
            free = (gp != 0.0) | (g == 0.0)
            mask = free.astype(float)
            hf = 0.5 * (h + h.T) * mask[:, None] * mask[None, :]
            eig, vec = np.linalg.eigh(hf)
            scale = max(float(np.max(np.abs(eig))), 1e-12)
            small = kkt <= self.gtol * max(1.0, abs(j))
            if small or not free.any():
                saddle = small and eig[0] < -1e-6 * scale
                return z, kkt, it - 1, ('saddle point (negative curvature)' if saddle
                                        else 'converged')
            proj = np.einsum('ij,i->j', vec, gp)
            while True:
                modified = np.maximum(np.abs(eig), 1e-10 * scale) + mu
                d = -np.einsum('ij,j->i', vec, proj / modified)
                d[~free] = 0.0
                trial = ocp.clip(z + d)
                step = trial - z
                slope = float(np.sum(g * step))
                predicted = -(slope + 0.5 * float(np.einsum('i,ij,j->', step, h, step)))
                j_trial = value(trial)
                if np.isfinite(j_trial) and j_trial < j + 1e-4 * min(slope, 0.0):
                    break
                # no decrease is resolvable in floating point any more
                if abs(predicted) <= 1e-13 * max(1.0, abs(j)) or mu > 1e10 * scale:
                    flat = kkt <= self.gtol_floor * max(1.0, abs(j))
                    return z, kkt, it, 'converged' if flat else 'line search failed'
                mu = max(4.0 * mu, 1e-4 * scale)
            z = trial
            j, g, h, finite = evaluate(z)
            if not finite:
                return z, inf, it, 'non-finite objective'
            mu = 0.0 if mu < 1e-6 * scale else mu / 8.0
        kkt = float(np.max(np.abs(ocp._project(z, g))))
        return z, kkt, max_iter, f'iteration limit ({max_iter}) reached'

    def _solve_one(self, z0, p, max_iter):
        """:meth:`solve_rows` of one problem (p (n_params,)), its outputs as rows of one."""
        ocp = self.ocp
        nq = ocp.nq
        path = ocp.path
        x0 = p[:2 * nq]
        bounds = ocp.path_bounds_for(x0)
        lam = np.zeros((4, path.h1.shape[0], nq))
        z = ocp.clip(np.array(z0, dtype=float))
        rho = self.rho0 * max(1.0, abs(ocp._objective(z, p)))
        iters = 0
        kkt = inf = float('inf')
        status = f'path bounds not met after {self.max_outer} outer iterations'
        prev = inf
        met = False
        violation = None        # of the constraints at the current z, once computed
        for _ in range(self.max_outer):
            def aug(zz, derivatives, lam=lam, rho=rho):
                return path.augmentation(zz, x0, bounds, lam, rho, derivatives)

            z, kkt, it, status = self._minimise_one(z, p, max_iter, aug)
            iters += it
            if status != 'converged':
                violation = None
                break
            c = path.constraints(z, x0, *bounds)
            violation = max(0.0, -float(np.min(c)))
            measure = float(np.max(np.abs(np.minimum(c, lam / rho))))
            lam = np.maximum(0.0, lam - rho * c)
            met = measure <= self.ctol
            if met:
                break
            if violation > 0.25 * prev and rho < self.rho_max:
                rho *= 10.0
            prev = violation
        if status == 'converged' and not met:
            status = f'path bounds not met after {self.max_outer} outer iterations'
        if violation is None:
            violation = max(0.0, -float(np.min(path.constraints(z, x0, *bounds))))
        if status == 'converged' and violation > self.ctol:
            status = f'path bounds violated by {violation:.2e}'
        return (z[None, :], np.array([ocp._objective(z, p)]), np.array([kkt]),
                np.array([iters]), np.array([status], dtype=object), np.array([violation]))

    def solve(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """
        Solve the forward problem from a start state.

        Parameters
        ----------
        x0 : array_like
            (2 nq,) start state (q0, qd0).
        target : array_like
            Target hand position c, m.
        w_p, w_v : float
            Weights of eq. (2.7) or (2.8).
        warm : array_like, optional
            (nz,) decision vector to start from (only this start is used).
        starts : array_like, optional
            (n, nz) decision vectors to start from (default
            :func:`~ocr_nodes.core.ocp.starts.initial_guesses`).
        n_random : int
            Extra random starts (:func:`~ocr_nodes.core.ocp.starts.random_starts`), as the
            thesis's 20-40 random initialisations; needs ``rng``.
        rng : numpy.random.Generator, optional
            Source of the random starts.

        Returns
        -------
        ForwardSolution
            The converged solution with the lowest cost; if no start converged,
            ``success`` is False and ``message`` says why (the arrays then show the best
            unconverged iterate, which must not be used as a result).

        """
        ocp = self.ocp
        t_start = time.perf_counter()
        z, _, ok, status, iters, kkt, n_starts = self.solve_z(x0, target, w_p, w_v, warm,
                                                              starts, n_random, rng)
        solve_ms = 1e3 * (time.perf_counter() - t_start)
        return ocp.solution(x0, target, w_p, w_v, z, success=ok, message=status,
                            solve_ms=solve_ms, iterations=iters, kkt=kkt, starts=n_starts)

    def solve_z(self, x0, target, w_p, w_v, warm=None, starts=None, n_random=0, rng=None):
        """
        Solve as :meth:`solve` but return only the decision vector and the solver report.

        For callers that solve many times and need z only (the inverse fit of ch. 3): no
        grid trajectory, hand path or cost terms are built.

        Parameters
        ----------
        x0, target, w_p, w_v, warm, starts, n_random, rng
            As for :meth:`solve`.

        Returns
        -------
        tuple
            (z (nz,), J, success, message, iterations, kkt, starts).

        """
        ocp = self.ocp
        p = ocp.params_vector(x0, target, w_p, w_v)
        if warm is not None:
            candidates = np.asarray(warm, dtype=float).reshape(1, ocp.nz)
        elif starts is not None:
            candidates = np.atleast_2d(np.asarray(starts, dtype=float))
        else:
            candidates = initial_guesses(self.ocp, x0, target)
        if n_random:
            if rng is None:
                raise ValueError('random starts need a numpy Generator (rng)')
            candidates = np.concatenate([candidates, random_starts(self.ocp, int(n_random), rng)])
        driver = self.driver() if len(candidates) == 1 else None
        if driver is not None:
            z, j, kkt, it, status, _ = driver.solve_one(candidates[0], p, self.max_iter)
            return z, j, status == 'converged', status, it, kkt, 1
        zs, js, kkts, iters, statuses, _ = self.solve_rows(
            candidates, np.repeat(p[None, :], len(candidates), axis=0), self.max_iter)
        best = None
        for i in range(len(candidates)):
            key = (statuses[i] != 'converged', js[i] if np.isfinite(js[i]) else np.inf)
            if best is None or key < best[0]:
                best = (key, i)
        i = best[1]
        return (zs[i], float(js[i]), statuses[i] == 'converged', statuses[i], int(iters[i]),
                float(kkts[i]), len(candidates))

    def solve_batch(self, X0, target, w_p, w_v, warm=None, max_iter=None):
        """
        Receding-horizon solves (eq. (4.3)) from many start states.

        Parameters
        ----------
        X0 : array_like
            (N, 2 nq) start states (any velocities).
        target : array_like
            (nc,) common target or (N, nc) one per start.
        w_p, w_v : float or array_like
            Weights, scalars or (N,).
        warm : array_like, optional
            (N, nz) warm starts (e.g. the previous plans, or :meth:`CubicOCP.shift` of them);
            rows with non-finite entries, and all rows when None, start from the first
            guess of :func:`~ocr_nodes.core.ocp.starts.initial_guesses`.
        max_iter : int, optional
            Newton iterations per solve (default ``self.max_iter``).

        Returns
        -------
        tuple
            Z (N, nz) solutions and success (N,) bool. A failed row holds the last
            iterate (finite when the evaluation was finite).

        """
        ocp = self.ocp
        X0 = np.atleast_2d(np.asarray(X0, dtype=float))
        n = X0.shape[0]
        targets = _as_rows(target, n, ocp.nc, 'target')
        wp = np.broadcast_to(np.asarray(w_p, dtype=float), (n,))
        wv = np.broadcast_to(np.asarray(w_v, dtype=float), (n,))
        if warm is None:
            warm = np.full((n, ocp.nz), np.nan)
        warm = _as_rows(warm, n, ocp.nz, 'warm')
        max_iter = self.max_iter if max_iter is None else int(max_iter)
        if n == 0:
            return np.zeros((0, ocp.nz)), np.zeros(0, dtype=bool)
        P = np.stack([ocp.params_vector(X0[i], targets[i], wp[i], wv[i]) for i in range(n)])
        has_warm = np.all(np.isfinite(warm), axis=1)
        Z0 = warm.copy()
        for i in np.flatnonzero(~has_warm):
            Z0[i] = initial_guesses(self.ocp, X0[i], targets[i])[0]
        Z, J, _, _, status, _ = self.solve_rows(Z0, P, max_iter)
        success = status == 'converged'
        retry = np.flatnonzero(~success & has_warm)
        if retry.size:
            # one cold retry from the standard guess
            cold = np.stack([initial_guesses(self.ocp, X0[i], targets[i])[0] for i in retry])
            Z2, J2, _, _, status2, _ = self.solve_rows(cold, P[retry], max_iter)
            take = (status2 == 'converged') | (np.isfinite(J2) & ~np.isfinite(J[retry]))
            Z[retry[take]] = Z2[take]
            success[retry[take]] = status2[take] == 'converged'
        return Z, success.astype(bool)
