"""
Receding-horizon state transition x_k+1 = F(x_k, m_k+1) of eq. (4.4), thesis sec. 4.1.

For a particle in state ``x_k`` whose next mode is ``m_k+1 = i``, the free-final-time
optimal control problem of eq. (4.3) is solved for the i-th primitive's cost ``J_i`` (the
reaching cost of eq. (2.7) with the primitive's target and weights) starting from ``x_k``;
the optimal control is applied over the sampling interval ``dt`` and the rest of the plan is
discarded. With the cubic-polynomial transcription of sec. 2.1.1
(:class:`ocr_nodes.core.ocp.cubic.CubicOCP`, decision vector z = (q_f, qd_f, log tf)) the
dynamics hold by construction, so applying the optimal control for ``dt`` is evaluating the
planned trajectory at ``t = dt`` (``CubicOCP.state_at``, clipped to the planned tf).

Solving, for all particles at once:

* warm start: a particle whose previous plan was for the same mode starts from that plan
  shifted by ``dt`` (``CubicOCP.shift``: same final state, tf - dt); a particle entering a
  mode starts from its lineage's last plan for that mode, or from the mode's nominal plan
  (one cold solve per mode from a reference posture, at construction). Because z is the
  final state and the duration, these are good starts from any nearby state;
* chord tier (:class:`~ocr_nodes.core.recognition.tiers.chord.ChordNewton`, the real-time path): a
  particle whose lineage has a plan for the same mode and a Newton matrix H~ (the
  eigenvalue-modified exact Hessian of an earlier converged plan, BFGS-updated by every later solve
  and carried in the memory through resampling) takes chord / quasi-Newton steps z <- z - H~^-1
  g(z) from the shifted plan, all iterations of all particles in one call of generated C
  (:class:`~ocr_nodes.core.recognition.tiers.chord.ChordDriver`, exact gradients); it is accepted
  when the error estimates of the planned state at ``dt`` (1e-6), of z (1e-3) and of the projected
  gradient (1e-5 relative to J) are met and J is not above its value at the particle's own warm
  start (the descent test: the steps have no line search and can jump to another KKT point, e.g.
  the corner of the joint box, that the Newton tier, a descent method from the same warm start,
  never reaches). A particle entering a mode, or one whose chord is rejected, starts from the plan
  and H~ of the nearest particle solved in that mode in this step. Those still open are far from
  every particle solved in the mode (typically they enter it from another mode's part of the state
  cloud): per mode, one in ``cluster_size`` of them, chosen by farthest-point sampling
  (:meth:`_representatives`), is solved by the Newton tier below from the better of its own and the
  borrowed start, and the others take chord steps from their nearest representative's plan and
  exact Hessian (at 7 Hz, 5000 particles, this halved the particles left to the Newton tier's
  costly iterations and cut the median step by a quarter). Last, one fresh exact Hessian at the
  warm start. All under the same descent test against the particle's own warm start. Particles not
  accepted go on to the Newton iterations below;
* fast path (:class:`BatchedNewton`): a few iterations of the same projected damped Newton
  method as ``CubicOCP._minimise_rows`` (exact Hessian, eigenvalue modification, Levenberg
  damping, Armijo acceptance, tf kept in its box), vectorised over the particles (one
  compiled derivative call per particle, ``CubicOCP.derivatives_rows``); a particle has
  converged when its projected gradient meets the solver's tolerance or its last Newton step
  moved the planned state at ``dt`` by less than ``state_tol``;
* exact fallback: particles that have not converged within ``fast_iterations`` (or whose
  evaluation failed) are solved by ``CubicOCP.solve_batch`` to its full tolerance. The share
  of particles that needed it is reported as ``fallback_share`` (``exact_fallback_share``
  of the recognizer). A failed exact solve keeps its last finite iterate, otherwise the
  warm start. Particles solved by the Newton or the exact tier get a fresh H~ at their plan.

The memory (last z per mode, start state and mode of the latest plan) travels with each
particle through resampling: the filter reorders it by ancestor.
"""
import math
import time

import numpy as np
from ocr_nodes.core.ocp.path_bounds import path_violation
from ocr_nodes.core.recognition.tiers.chord import BatchGradient, ChordNewton, modified_hessian
from ocr_nodes.core.recognition.tiers.newton import BatchedNewton


class RecedingHorizonTransition:
    """
    F(x, m) of eq. (4.4) over a batch of particles.

    Parameters
    ----------
    ocp : CubicOCP or dict
        Forward optimal control problem built once for the arm (3D or planar), providing
        ``solve``, ``solve_batch``, ``state_at``, ``shift``, ``params_vector`` and the
        compiled ``derivatives_rows`` / ``objective_rows``; or a dict action -> CubicOCP when the
        library mixes actions (reach, punch).
    library : PrimitiveLibrary
        The modes (targets ``c`` and weights ``w_p``, ``w_v`` of eq. (2.7)).
    reference_state : array_like, shape (2 nq,)
        Posture from which the nominal plan of each mode is computed (the cold warm start).
    fast_iterations : int
        Newton iterations of the fast path before the exact fallback (0 = always exact).
    state_tol : float
        Convergence threshold of the fast path: change of the planned state at ``dt`` made
        by the last Newton step (inf-norm; rad, rad/s).
    chord_steps : int
        Gradient evaluations of the chord tier
        (:class:`~ocr_nodes.core.recognition.tiers.chord.ChordNewton`) tried before the Newton
        iterations; 0 disables the tier (it is also off when ``fast_iterations`` is 0).
    chord_ztol : float
        Largest accepted error estimate of a chord solution (inf-norm in z).
    chord_state_tol : float
        Largest accepted error estimate of the planned state at ``dt`` of a chord solution
        (inf-norm; rad, rad/s). Tight: the filter's resampling amplifies differences of
        the predicted states, and at 1e-6 the mode posteriors of the fast filter follow the
        exact filter's (see ``ocr bench recognizer``).
    chord_kkt_tol : float
        Largest accepted estimate of the projected gradient after a chord solution,
        relative to max(1, |J|).
    cluster_size : int
        Particles per representative among those no chord start reached (see above);
        0 turns the representatives off.

    """

    def __init__(self, ocp, library, reference_state, fast_iterations=8, state_tol=1e-3,
                 chord_steps=16, chord_ztol=1e-3, chord_state_tol=1e-6,
                 chord_kkt_tol=1e-5, cluster_size=16):
        actions = sorted({p.action for p in library.primitives})
        self.ocps = dict(ocp) if isinstance(ocp, dict) else {a: ocp for a in actions}
        missing = [a for a in actions if a not in self.ocps]
        if missing:
            raise ValueError('no optimal control problem for action(s) %s' % ', '.join(missing))
        self.mode_ocps = [self.ocps[p.action] for p in library.primitives]
        self.mode_actions = [p.action for p in library.primitives]
        self.library = library
        self.n_modes = library.n_modes
        self.targets = library.targets
        self.w_p = np.array([p.w_p for p in library.primitives], dtype=float)
        self.w_v = np.array([p.w_v for p in library.primitives], dtype=float)
        self.reference_state = np.asarray(reference_state, dtype=float)
        self.state_dim = self.reference_state.size
        self.fast_iterations = int(fast_iterations)
        self.state_tol = float(state_tol)
        self.cluster_size = int(cluster_size)
        # metric of the donor and representative searches: joint angles (rad) and a tenth of
        # the joint velocities (rad/s), the ratio of the process noise of eq. (4.6)
        nq = self.state_dim // 2
        self._donor_scale = np.r_[np.ones(nq), np.full(self.state_dim - nq, 0.1)]
        self.newton = {a: BatchedNewton(o) for a, o in self.ocps.items()}
        self.chord_steps = int(chord_steps) if self.fast_iterations > 0 else 0
        self.chord = {}
        if self.chord_steps > 0:
            for action, o in self.ocps.items():
                self.chord[action] = ChordNewton(o, BatchGradient(o), ztol=chord_ztol,
                                                 state_tol=chord_state_tol,
                                                 kkt_tol=chord_kkt_tol)
        nominal, nominal_tf, ok = [], [], []
        for i in range(self.n_modes):
            sol = self.mode_ocps[i].solve(self.reference_state, self.targets[i], self.w_p[i],
                                          self.w_v[i])
            nominal.append(np.asarray(sol.z, dtype=float))
            nominal_tf.append(float(sol.tf))
            ok.append(bool(sol.success))
        self.nominal_z = np.stack(nominal)
        self.nominal_tf = np.array(nominal_tf)
        self.nominal_success = np.array(ok)
        for i in range(self.n_modes):
            # builds (or loads) each problem's compiled path check now, not in the first step
            path_violation(self.mode_ocps[i], self.nominal_z[i:i + 1],
                           self.reference_state[None, :])
        self.nz = self.nominal_z.shape[1]
        self.last_info = {}

    def initial_memory(self, n):
        """
        Return empty per-particle memory for ``n`` particles.

        Parameters
        ----------
        n : int
            Number of particles.

        Returns
        -------
        dict
            ``z`` (n, K, nz): last decision vector per mode (NaN = never solved);
            ``origin`` (n, 2 nq): state the particle's latest plan started from (NaN
            before the first step); ``plan_mode`` (n,): the mode of that plan (-1 before);
            ``hess`` (n, nz, nz): positive definite Newton matrix of that plan, from an exact
            Hessian of the lineage (NaN = none; the chord tier's H~).

        """
        return {'z': np.full((n, self.n_modes, self.nz), np.nan),
                'origin': np.full((n, self.state_dim), np.nan),
                'plan_mode': np.full(n, -1, dtype=int),
                'hess': np.full((n, self.nz, self.nz), np.nan)}

    def warm_starts(self, memory, modes, dt):
        """
        Warm-start decision vectors of every particle for its next mode.

        Parameters
        ----------
        memory : dict
            Per-particle memory (:meth:`initial_memory`).
        modes : numpy.ndarray of int, shape (N,)
            Next mode of each particle.
        dt : float
            Time since the latest plans were made (s).

        Returns
        -------
        numpy.ndarray, shape (N, nz)
            The previous plan shifted by ``dt`` when it was for the same mode; else the
            lineage's last plan for the mode; else the mode's nominal plan.

        """
        n = modes.size
        warm = memory['z'][np.arange(n), modes].copy()
        same = memory['plan_mode'] == modes
        for action, ocp in self.ocps.items():
            sel = same & np.isin(modes, [i for i, a in enumerate(self.mode_actions)
                                         if a == action])
            if np.any(sel):
                warm[sel] = ocp.shift(warm[sel], dt)
        missing = ~np.all(np.isfinite(warm), axis=1)
        warm[missing] = self.nominal_z[modes[missing]]
        return warm

    def _params(self, ocp, states, modes):
        """Parameter rows p = (x0, c, w_p, w_v) of a batch (``CubicOCP.layout``)."""
        return ocp.layout.rows(states, self.targets[modes], self.w_p[modes], self.w_v[modes])

    def __call__(self, states, modes, memory, dt):
        """
        Advance every particle by one sampling interval, eq. (4.12).

        Parameters
        ----------
        states : array_like, shape (N, 2 nq)
            x_k of each particle.
        modes : array_like of int, shape (N,)
            m_k+1 of each particle (already drawn from the Markov chain).
        memory : dict or None
            Per-particle memory; ``None`` starts a fresh one.
        dt : float
            Sampling interval (s).

        Returns
        -------
        x_next : numpy.ndarray, shape (N, 2 nq)
            F(x_k, m_k+1), the planned state at ``dt`` (NaN rows for non-finite states).
        memory : dict
            Updated memory (a new dict; the input is not modified).
        info : dict
            ``solves`` (particles), ``fallback_share`` (share solved by the exact
            fallback), ``failed_share`` (share whose exact solve failed too),
            ``solve_ms``.

        """
        start = time.perf_counter()
        states = np.asarray(states, dtype=float)
        modes = np.asarray(modes, dtype=int)
        n = states.shape[0]
        memory = self.initial_memory(n) if memory is None else {
            key: value.copy() for key, value in memory.items()}
        if 'hess' not in memory:
            memory['hess'] = np.full((n, self.nz, self.nz), np.nan)
        x_next = np.full_like(states, np.nan)
        finite = np.all(np.isfinite(states), axis=1)
        warm = self.warm_starts(memory, modes, dt)
        fallbacks = failures = chord_count = borrowed = newton_count = refreshed = gradients = 0
        rescued = 0
        for action, ocp in self.ocps.items():
            mode_ids = [i for i, a in enumerate(self.mode_actions) if a == action]
            index = np.flatnonzero(finite & np.isin(modes, mode_ids))
            if index.size == 0:
                continue
            x0, m, w0 = states[index], modes[index], warm[index]
            params = self._params(ocp, x0, m)
            z = w0.copy()
            ok = np.zeros(index.size, dtype=bool)
            hm = memory['hess'][index]
            fresh = np.ones(index.size, dtype=bool)   # needs an exact Hessian at its plan
            if self.chord_steps > 0:
                chord = self.chord[action]

                def chord_try(rows, start, hess, j_max=None):
                    """Chord steps for ``rows``; take the accepted ones; (count, gradients)."""
                    zc, okc, hc, _, ev = chord.solve(start, params[rows], hess, x0[rows], dt,
                                                     self.chord_steps, j_max)
                    acc = rows[okc]
                    z[acc] = zc[okc]
                    hm[acc] = hc[okc]
                    ok[acc] = True
                    fresh[acc] = False
                    return acc.size, ev

                same = ((memory['plan_mode'][index] == m)
                        & np.all(np.isfinite(hm), axis=(1, 2)))
                ci = np.flatnonzero(same)
                if ci.size:
                    n_acc, ev = chord_try(ci, w0[ci], hm[ci])
                    gradients += ev
                    chord_count += n_acc
                # entering a mode, or a rejected chord: start from the plan and Newton
                # matrix of the nearest particle solved in the same mode in this step
                rescue_start = w0.copy()
                ei = np.flatnonzero(~ok)
                # a borrowed start must not lead above the particle's own warm start, where
                # the Newton tier would start its descent (saddles, worse optima)
                j_own = np.full(index.size, np.inf)
                if ei.size:
                    j_own[ei] = chord.gradient(w0[ei], params[ei])[0]
                    gradients += ei.size
                if ei.size and np.any(ok):
                    donor = self._nearest_donors(x0, m, ok, ei)
                    has = donor >= 0
                    if np.any(has):
                        bi, dn = ei[has], donor[has]
                        rescue_start[bi] = z[dn]
                        n_acc, ev = chord_try(bi, z[dn], hm[dn], j_own[bi])
                        gradients += ev
                        chord_count += n_acc
                        borrowed += n_acc
                # still open: far from every particle solved in the mode (typically particles
                # entering it from another mode's part of the state cloud). A few of them,
                # farthest-point representatives, one per ``cluster_size`` per mode, are
                # solved by the Newton tier from the better of their own and the borrowed
                # start; the others take chord steps from the plan and exact Hessian of their
                # representative, a start in their own part of the cloud
                ri = np.flatnonzero(~ok)
                if ri.size and self.cluster_size > 0 and self.fast_iterations > 0:
                    reps, owner = self._representatives(x0, m, ri, self.cluster_size)
                    j_borrowed = np.full(reps.size, np.inf)
                    moved = np.any(rescue_start[reps] != w0[reps], axis=1)
                    if np.any(moved):
                        j_borrowed[moved] = chord.gradient(rescue_start[reps[moved]],
                                                           params[reps[moved]])[0]
                        gradients += int(np.count_nonzero(moved))
                    start_r = np.where((j_borrowed < j_own[reps])[:, None],
                                       rescue_start[reps], w0[reps])
                    zr, okr, _ = self.newton[action].solve(
                        start_r, params[reps], self.fast_iterations, self.state_tol,
                        x0=x0[reps], dt=dt)
                    # a representative's iterate is a start for its members (and for itself
                    # when the Newton tier stopped short of its test) wherever it is finite
                    usable = np.flatnonzero(np.all(np.isfinite(zr), axis=1))
                    if usable.size:
                        _, _, h = ocp.derivatives_rows(zr[usable], params[reps[usable]])
                        refreshed += usable.size
                        finite_h = np.all(np.isfinite(h), axis=(1, 2))
                        usable, h = usable[finite_h], h[finite_h]
                        source = reps[usable]
                        z_rep, h_rep = zr[usable], modified_hessian(h)
                        solved = okr[usable]
                        z[source[solved]] = z_rep[solved]
                        hm[source[solved]] = h_rep[solved]
                        ok[source[solved]] = True
                        fresh[source[solved]] = False
                        newton_count += int(np.count_nonzero(solved))
                        slot = np.full(index.size, -1)   # row of each source in z_rep
                        slot[source] = np.arange(source.size)
                        k = np.where(owner >= 0, slot[np.maximum(owner, 0)], -1)
                        members = np.flatnonzero(~ok & (k >= 0))
                        if members.size:
                            k = k[members]
                            rescue_start[members] = z_rep[k]
                            n_acc, ev = chord_try(members, z_rep[k], h_rep[k], j_own[members])
                            gradients += ev
                            chord_count += n_acc
                            borrowed += n_acc
                # still open: one exact Hessian at the warm start (the donor's plan where
                # there is one), then chord steps again
                ti = np.flatnonzero(~ok)
                if ti.size:
                    _, _, h = ocp.derivatives_rows(rescue_start[ti], params[ti])
                    good = np.all(np.isfinite(h), axis=(1, 2))
                    ti, h = ti[good], h[good]
                    refreshed += ti.size
                if ti.size:
                    n_acc, ev = chord_try(ti, rescue_start[ti], modified_hessian(h), j_own[ti])
                    gradients += ev
                    rescued += n_acc
            todo = np.flatnonzero(~ok)
            if todo.size and self.fast_iterations > 0:
                zn, okn, _ = self.newton[action].solve(
                    w0[todo], params[todo], self.fast_iterations, self.state_tol,
                    x0=x0[todo], dt=dt)
                z[todo] = zn
                ok[todo] = okn
                newton_count += int(np.count_nonzero(okn))
            elif todo.size:
                z[todo] = w0[todo]
            redo = np.flatnonzero(~ok)
            fallbacks += redo.size
            for mode in np.unique(m[redo]):
                sel = redo[m[redo] == mode]
                start_z = np.where(np.all(np.isfinite(z[sel]), axis=1)[:, None], z[sel],
                                   w0[sel])
                z_exact, success = ocp.solve_batch(x0[sel], self.targets[mode],
                                                   self.w_p[mode], self.w_v[mode], start_z)
                z_exact = np.asarray(z_exact, dtype=float)
                usable = success | np.all(np.isfinite(z_exact), axis=1)
                z_exact[~usable] = w0[sel][~usable]
                failures += int(np.count_nonzero(~np.asarray(success, dtype=bool)))
                z[sel] = z_exact
            if self.chord_steps > 0:
                ri = np.flatnonzero(fresh & np.all(np.isfinite(z), axis=1))
                if ri.size:
                    _, _, h = ocp.derivatives_rows(z[ri], params[ri])
                    good = np.all(np.isfinite(h), axis=(1, 2))
                    hm[ri[good]] = modified_hessian(h[good])
                    hm[ri[~good]] = np.nan
                    refreshed += ri.size
                memory['hess'][index] = hm
            x_next[index] = ocp.state_at(x0, z, float(dt))
            memory['z'][index, m] = z
            memory['origin'][index] = x0
            memory['plan_mode'][index] = m
        info = {'solves': int(n), 'fallback_share': fallbacks / n if n else 0.0,
                'failed_share': failures / n if n else 0.0,
                'chord_share': chord_count / n if n else 0.0,
                'borrowed_share': borrowed / n if n else 0.0,
                'rescued_share': rescued / n if n else 0.0,
                'newton_share': newton_count / n if n else 0.0,
                'hessian_refresh_share': refreshed / n if n else 0.0,
                'gradients_per_solve': gradients / n if n else 0.0,
                'solve_ms': 1e3 * (time.perf_counter() - start)}
        self.last_info = info
        return x_next, memory, info

    def _representatives(self, x0, modes, index, size):
        """
        Farthest-point representatives of particles, per mode, and the nearest one of each.

        In the metric of :meth:`_nearest_donors`. Per mode, ``ceil(n / size)`` representatives
        of its ``n`` particles of ``index``: the first is the particle nearest the mode's
        mean, each next one the particle farthest from those chosen (every particle is then
        within the covering radius of one).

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

        Returns
        -------
        (numpy.ndarray, numpy.ndarray)
            Representatives (indices into x0) and, per particle of x0, the index of its
            representative (-1 outside ``index``).

        """
        scale = self._donor_scale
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

    def _nearest_donors(self, x0, modes, solved, index, max_donors=1024):
        """
        Nearest solved particle of the same mode for each particle of ``index``.

        Distances use the joint angles (rad) and a tenth of the joint velocities (rad/s),
        the ratio of the process noise of eq. (4.6); at most ``max_donors`` candidates per
        mode (evenly strided). Returns the donor index per entry of ``index`` (-1: none).
        """
        donor = np.full(index.size, -1, dtype=int)
        xs = x0 * self._donor_scale
        for mode in np.unique(modes[index]):
            rows = np.flatnonzero(modes[index] == mode)
            cand = np.flatnonzero(solved & (modes == mode))
            if cand.size == 0:
                continue
            if cand.size > max_donors:
                cand = cand[np.linspace(0, cand.size - 1, max_donors).astype(int)]
            a, b = xs[index[rows]], xs[cand]
            d2 = (np.sum(a * a, axis=1)[:, None] + np.sum(b * b, axis=1)[None, :]
                  - 2.0 * a @ b.T)
            donor[rows] = cand[np.argmin(d2, axis=1)]
        return donor

    def planned_states(self, mode, origin, z, times):
        """
        States along one particle's plan.

        Parameters
        ----------
        mode : int
            Mode of the plan (selects the optimal control problem).
        origin : array_like, shape (2 nq,)
            State the plan starts from.
        z : array_like, shape (nz,)
            Decision vector of the plan.
        times : array_like, shape (n,)
            Times after the plan's start (s); clipped to its tf by ``state_at``.

        Returns
        -------
        numpy.ndarray, shape (n, 2 nq)

        """
        ocp = self.mode_ocps[int(mode)]
        origin = np.asarray(origin, dtype=float)[None, :]
        z = np.asarray(z, dtype=float)[None, :]
        return np.stack([np.asarray(ocp.state_at(origin, z, float(t)))[0]
                         for t in np.atleast_1d(times)])
