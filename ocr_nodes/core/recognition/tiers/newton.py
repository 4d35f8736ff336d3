"""
The Newton tier of the receding-horizon solves: a few batched projected Newton iterations.

The same projected damped Newton method as the exact solver
(:class:`~ocr_nodes.core.ocp.newton.ExactSolver`: exact Hessian, eigenvalue modification,
Levenberg damping, Armijo acceptance, tf kept in its box) without the augmented Lagrangian,
vectorised over the particles (:class:`BatchedNewton`), with a convergence test on the
planned state at ``dt`` (the only part of a plan that eq. (4.4) uses). :class:`NewtonTier`
runs it from each open particle's own warm start; a particle is accepted when its projected
gradient meets the solver's tolerance or its last Newton step moved the planned state at
``dt`` by less than ``state_tol``, and its plan meets the path bounds. The chord tier also
uses it for its representatives. The iterations of a batch run in generated C
(:class:`~ocr_nodes.core.recognition.tiers.newton_driver.NewtonDriver`, one call), with
:meth:`BatchedNewton.solve_numpy` as the numpy reference.
"""
import numpy as np
from ocr_nodes.core.ocp.path_bounds import path_violation
from ocr_nodes.core.recognition.tiers.base import SolverTier
from ocr_nodes.core.recognition.tiers.newton_driver import NewtonDriver


class BatchedNewton:
    """
    Projected damped Newton iterations on many cubic problems at once.

    Parameters
    ----------
    ocp : CubicOCP
        Problem whose ``derivatives_rows(z, p) -> (J, g, H)`` and ``objective_rows(z, p)
        -> J`` evaluate the batch (one compiled call per problem, ~10 us: the Newton tier
        holds a few dozen particles per step); ``p = (x0, c, w_p, w_v)`` per problem.
    fused : bool
        Run every iteration of every problem in generated C
        (:class:`~ocr_nodes.core.recognition.tiers.newton_driver.NewtonDriver`, one call
        per batch) instead of numpy (:meth:`solve_numpy`, the reference); falls back to
        numpy without a C compiler or without the problem's derivative graphs. Same rules,
        iterates equal up to the rounding of the eigen-decomposition.

    """

    def __init__(self, ocp, fused=True):
        self.ocp = ocp
        self.nz = int(ocp.nz)
        self.lower = np.asarray(ocp.z_lower, dtype=float)
        self.upper = np.asarray(ocp.z_upper, dtype=float)
        self.fused = None
        # the driver's C plans on the joints' cubic (its ocr_state_at) or calls the
        # problem's compiled state function (another family of plans)
        if (fused and getattr(ocp, 'compiled', False) and hasattr(ocp, 'objective_graph')
                and (getattr(ocp, 'path_family', 'joint') == 'joint'
                     or getattr(ocp, 'state_library', None) is not None)):
            # generated C, compiled once per problem and cached on disk (None: no compiler)
            driver = NewtonDriver(ocp)
            self.fused = driver if driver.compiled else None

    def _project(self, z, g):
        """Projected gradient: zero where z sits at a bound of its box and g points out."""
        tol = 1e-12 * np.maximum(1.0, np.abs(z))
        at_lo = (z <= self.lower + tol) & (g > 0.0)
        at_hi = (z >= self.upper - tol) & (g < 0.0)
        return np.where(at_lo | at_hi, 0.0, g)

    def clip(self, z):
        """Project decision vectors onto the box of z."""
        return np.clip(z, self.lower, self.upper)

    def path_violation(self, z, x0):
        """Largest violation of the interior path bounds (see :func:`path_violation`)."""
        return path_violation(self.ocp, z, x0)

    def solve(self, z0, p, iterations=4, state_tol=1e-3, x0=None, dt=None, gtol=1e-8,
              max_backtracks=8):
        """
        Run up to ``iterations`` Newton iterations from ``z0`` on every problem.

        Parameters
        ----------
        z0 : numpy.ndarray, shape (N, nz)
            Warm starts (finite).
        p : numpy.ndarray, shape (N, np)
            Parameter vectors.
        iterations : int
            Newton iterations at most.
        state_tol : float
            With ``x0`` and ``dt``: a problem has converged when its last Newton step
            changed the planned state at ``dt`` (the only part of the plan the transition
            uses) by less than this (inf-norm, rad and rad/s); Newton's quadratic
            convergence leaves the remaining change far smaller. Without them the same
            test is applied to the step in z.
        x0 : numpy.ndarray, shape (N, 2 nq), optional
            Start states (for the state test).
        dt : float, optional
            Sampling interval (for the state test).
        gtol : float
            Also converged when the projected gradient is below ``gtol * max(1, |J|)``
            (the criterion of ``CubicOCP``).
        max_backtracks : int
            Damping increases tried per iteration before giving up on a problem.

        Returns
        -------
        (numpy.ndarray, numpy.ndarray, int)
            z (N, nz), converged (N,) bool and the number of derivative evaluations
            (problem-wise) spent.

        """
        if self.fused is None:
            return self.solve_numpy(z0, p, iterations, state_tol, x0, dt, gtol, max_backtracks)
        z0 = np.asarray(z0, dtype=float)
        n = z0.shape[0]
        if n == 0:
            return self.clip(np.array(z0, dtype=float, copy=True)), np.zeros(0, dtype=bool), 0
        use_state = x0 is not None and dt is not None
        xs = np.asarray(x0, dtype=float) if x0 is not None else np.zeros((n, 2 * self.ocp.nq))
        const = np.concatenate((self.lower, self.upper, (
            float(dt) if use_state else 0.0, float(state_tol), float(gtol),
            1.0 if use_state else 0.0)))    # (np.r_ costs ~30 us a call here)
        z, ok, evaluations = self.fused(z0, p, xs, const, int(iterations), int(max_backtracks))
        if np.any(ok) and x0 is not None:
            idx = np.flatnonzero(ok)
            ok[idx[self.path_violation(z[idx], xs[idx]) > 1e-5]] = False
        return z, ok, evaluations

    def solve_numpy(self, z0, p, iterations=4, state_tol=1e-3, x0=None, dt=None, gtol=1e-8,
                    max_backtracks=8):
        """
        Run :meth:`solve` in numpy (the reference of the generated C).

        Parameters
        ----------
        z0, p, iterations, state_tol, x0, dt, gtol, max_backtracks
            As :meth:`solve`.

        Returns
        -------
        (numpy.ndarray, numpy.ndarray, int)
            As :meth:`solve`.

        """
        z = self.clip(np.array(z0, dtype=float, copy=True))
        n = z.shape[0]
        converged = np.zeros(n, dtype=bool)
        failed = np.zeros(n, dtype=bool)
        if n == 0:
            return z, converged, 0
        use_state = x0 is not None and dt is not None
        j, g, h = self.ocp.derivatives_rows(z, p)
        evaluations = n
        bad = ~(np.isfinite(j) & np.all(np.isfinite(g), axis=1)
                & np.all(np.isfinite(h), axis=(1, 2)))
        failed |= bad
        active = np.flatnonzero(~failed)
        for it in range(int(iterations)):
            if active.size == 0:
                break
            za, ja, ga, ha = z[active], j[active], g[active], h[active]
            gp = self._project(za, ga)
            small = np.max(np.abs(gp), axis=1) <= gtol * np.maximum(1.0, np.abs(ja))
            converged[active[small]] = True
            keep = ~small
            active, za, ja, ga, ha, gp = (active[keep], za[keep], ja[keep], ga[keep], ha[keep],
                                          gp[keep])
            if active.size == 0:
                break
            # variables held at a bound of the box drop out of the Newton system
            fixed = (gp == 0.0) & (ga != 0.0)
            hs = 0.5 * (ha + np.swapaxes(ha, 1, 2))
            keep_mask = (~fixed).astype(float)
            hs = hs * keep_mask[:, :, None] * keep_mask[:, None, :]
            rows, cols = np.nonzero(fixed)
            hs[rows, cols, cols] = 1.0
            eig, vec = np.linalg.eigh(hs)
            scale = np.maximum(np.max(np.abs(eig), axis=1), 1e-12)
            proj = np.einsum('nij,ni->nj', vec, gp)
            mu = np.zeros(active.size)
            pending = np.ones(active.size, dtype=bool)
            trial_z = za.copy()
            for _ in range(int(max_backtracks)):
                idx = np.flatnonzero(pending)
                if idx.size == 0:
                    break
                modified = (np.maximum(np.abs(eig[idx]), 1e-10 * scale[idx, None])
                            + mu[idx, None])
                d = -np.einsum('nij,nj->ni', vec[idx], proj[idx] / modified)
                d[fixed[idx]] = 0.0
                trial = self.clip(za[idx] + d)
                step = trial - za[idx]
                slope = np.sum(ga[idx] * step, axis=1)
                j_trial = self.ocp.objective_rows(trial, p[active[idx]])
                tiny = np.max(np.abs(step), axis=1) < 1e-14
                ok = (np.isfinite(j_trial) & (j_trial <= ja[idx] + 1e-4 * np.minimum(slope, 0.0))
                      & ((j_trial < ja[idx]) | tiny))
                acc = idx[ok]
                trial_z[acc] = trial[ok]
                pending[acc] = False
                rej = idx[~ok]
                mu[rej] = np.maximum(4.0 * mu[rej], 1e-4 * scale[rej])
            failed[active[pending]] = True
            moved = active[~pending]
            new_z, old_z = trial_z[~pending], za[~pending]
            if use_state:
                x_new = self.ocp.state_at(x0[moved], new_z, float(dt))
                x_old = self.ocp.state_at(x0[moved], old_z, float(dt))
                change = np.max(np.abs(x_new - x_old), axis=1)
            else:
                change = np.max(np.abs(new_z - old_z), axis=1)
            z[moved] = new_z
            # only an undamped Newton step is near quadratic convergence
            done = (change < state_tol) & (mu[~pending] == 0.0)
            converged[moved[done]] = True
            active = moved[~done]
            if active.size and it + 1 < int(iterations):
                j_a, g_a, h_a = self.ocp.derivatives_rows(z[active], p[active])
                evaluations += active.size
                finite = (np.isfinite(j_a) & np.all(np.isfinite(g_a), axis=1)
                          & np.all(np.isfinite(h_a), axis=(1, 2)))
                j[active], g[active], h[active] = j_a, g_a, h_a
                failed[active[~finite]] = True
                active = active[finite]
        ok = converged & ~failed
        if np.any(ok) and x0 is not None:
            # these iterations ignore the path bounds: accept only feasible solutions (an
            # inactive bound has a zero multiplier, so they solve the bounded problem too)
            idx = np.flatnonzero(ok)
            ok[idx[self.path_violation(z[idx], x0[idx]) > 1e-5]] = False
        return z, ok, evaluations


class NewtonTier(SolverTier):
    """
    The Newton tier: :class:`BatchedNewton` from each open particle's own warm start.

    Parameters
    ----------
    ocps : dict
        Action -> CubicOCP; one :class:`BatchedNewton` each.
    iterations : int
        Newton iterations per solve at most (at least 1); a particle not converged by then
        goes to the next tier.
    state_tol : float
        Convergence threshold: change of the planned state at ``dt`` made by the last
        Newton step (inf-norm; rad, rad/s).

    """

    name = 'newton'

    def __init__(self, ocps, iterations, state_tol=1e-3):
        if int(iterations) < 1:
            raise ValueError('newton_iterations must be >= 1 (got %s)' % iterations)
        self.iterations = int(iterations)
        self.state_tol = float(state_tol)
        self.solvers = {action: BatchedNewton(ocp) for action, ocp in ocps.items()}

    def iterate(self, batch, rows, start):
        """
        Run the Newton iterations on some problems of a batch.

        Parameters
        ----------
        batch : ActionBatch
            The batch (read only).
        rows : numpy.ndarray of int
            Its problems to solve.
        start : numpy.ndarray, shape (len(rows), nz)
            Their starts (finite).

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            Final iterates (len(rows), nz) and whether each converged and meets the path
            bounds.

        """
        z, ok, _ = self.solvers[batch.action].solve(
            start, batch.params[rows], self.iterations, self.state_tol, x0=batch.x0[rows],
            dt=batch.dt)
        return z, ok

    def solve(self, batch):
        """
        Iterate on every open particle; accept the converged ones.

        The others keep their last iterate as the next tier's start.

        Parameters
        ----------
        batch : ActionBatch
            Updated in place (``z``, ``accepted``, ``counts['newton']``).

        """
        rows = batch.open_rows()
        if rows.size == 0:
            return
        z, ok = self.iterate(batch, rows, batch.warm[rows])
        batch.z[rows] = z
        batch.accepted[rows] = ok
        batch.counts['newton'] += int(np.count_nonzero(ok))
