"""
Receding-horizon state transition x_k+1 = F(x_k, m_k+1) of eq. (4.4), thesis sec. 4.1.

For a particle in state ``x_k`` whose next mode is ``m_k+1 = i``, the free-final-time
optimal control problem of eq. (4.3) is solved for the i-th primitive's cost ``J_i`` (the
reaching cost of eq. (2.7) with the primitive's target and weights) starting from ``x_k``;
the optimal control is applied over the sampling interval ``dt`` and the rest of the plan is
discarded. With the cubic-polynomial transcription of sec. 2.1.1 (engineer B's
:class:`ocr_nodes.core.forward.CubicOCP`) the dynamics hold by construction, so applying the
optimal control for ``dt`` is evaluating the planned trajectory at ``t = dt``
(``CubicOCP.state_at``, clipped to the planned ``tf``).

All particles of one mode are solved in one ``CubicOCP.solve_batch`` call. Each particle
keeps, per mode, the decision vector ``z`` of its last solve for that mode as the warm start
of the next one; the memory travels with the particle through resampling (the filter
reorders it by ancestor). Modes never solved by a particle's lineage start from the mode's
nominal plan (one cold solve per mode from a reference posture, at construction).

A solve that reports failure keeps its result only if it is finite; otherwise the particle
follows its previous plan for that mode (if any) or the nominal one, evaluated from its
current state. The share of such fallbacks is reported per step.
"""
import math
import time

import numpy as np


class RecedingHorizonTransition:
    """
    F(x, m) of eq. (4.4) over a batch of particles.

    Parameters
    ----------
    ocp : CubicOCP or dict
        Forward optimal control problem built once for the arm (3D or planar), providing
        ``solve``, ``solve_batch`` and ``state_at``; or a dict action -> CubicOCP when the
        library mixes actions (reach, punch).
    library : PrimitiveLibrary
        The modes (targets ``c`` and weights ``w_p``, ``w_v`` of eq. (2.7)).
    reference_state : array_like, shape (2 nq,)
        Posture from which the nominal plan of each mode is computed (the cold warm start).

    """

    def __init__(self, ocp, library, reference_state):
        actions = sorted({p.action for p in library.primitives})
        self.ocps = dict(ocp) if isinstance(ocp, dict) else {a: ocp for a in actions}
        missing = [a for a in actions if a not in self.ocps]
        if missing:
            raise ValueError('no optimal control problem for action(s) %s' % ', '.join(missing))
        self.mode_ocps = [self.ocps[p.action] for p in library.primitives]
        self.library = library
        self.n_modes = library.n_modes
        self.targets = library.targets
        self.w_p = np.array([p.w_p for p in library.primitives], dtype=float)
        self.w_v = np.array([p.w_v for p in library.primitives], dtype=float)
        self.reference_state = np.asarray(reference_state, dtype=float)
        self.state_dim = self.reference_state.size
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
            before the first step); ``plan_mode`` (n,): the mode of that plan (-1 before).

        """
        return {'z': np.full((n, self.n_modes, self.nz), np.nan),
                'origin': np.full((n, self.state_dim), np.nan),
                'plan_mode': np.full(n, -1, dtype=int)}

    def warm_starts(self, memory, index, mode):
        """
        Warm-start decision vectors of the particles ``index`` for ``mode``.

        Parameters
        ----------
        memory : dict
            Per-particle memory (:meth:`initial_memory`).
        index : numpy.ndarray of int
            Particle indices.
        mode : int
            Mode index.

        Returns
        -------
        numpy.ndarray, shape (len(index), nz)
            The particle's last ``z`` for this mode, or the mode's nominal ``z``.

        """
        warm = memory['z'][index, mode].copy()
        missing = ~np.all(np.isfinite(warm), axis=1)
        warm[missing] = self.nominal_z[mode]
        return warm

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
            F(x_k, m_k+1), the planned state at ``dt``.
        memory : dict
            Updated memory (a new dict; the input is not modified).
        info : dict
            ``solves`` (number of particles solved), ``fallback_share`` (share whose
            solve failed and followed an earlier plan), ``solve_ms``.

        """
        start = time.perf_counter()
        states = np.asarray(states, dtype=float)
        modes = np.asarray(modes, dtype=int)
        n = states.shape[0]
        memory = self.initial_memory(n) if memory is None else {
            key: value.copy() for key, value in memory.items()}
        x_next = np.empty_like(states)
        fallbacks = 0
        for mode in range(self.n_modes):
            index = np.flatnonzero(modes == mode)
            if index.size == 0:
                continue
            x0 = states[index]
            warm = self.warm_starts(memory, index, mode)
            ocp = self.mode_ocps[mode]
            z, success = ocp.solve_batch(x0, self.targets[mode], self.w_p[mode],
                                         self.w_v[mode], warm)
            z = np.asarray(z, dtype=float)
            success = np.asarray(success, dtype=bool)
            usable = success | np.all(np.isfinite(z), axis=1)
            if not np.all(usable):
                z = z.copy()
                z[~usable] = warm[~usable]
            fallbacks += int(np.count_nonzero(~success))
            x_next[index] = ocp.state_at(x0, z, float(dt))
            memory['z'][index, mode] = z
            memory['origin'][index] = x0
            memory['plan_mode'][index] = mode
        info = {'solves': int(n), 'fallback_share': fallbacks / n if n else 0.0,
                'solve_ms': 1e3 * (time.perf_counter() - start)}
        self.last_info = info
        return x_next, memory, info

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
        origin = np.asarray(origin, dtype=float)[None, :]
        z = np.asarray(z, dtype=float)[None, :]
        ocp = self.mode_ocps[int(mode)]
        return np.stack([np.asarray(ocp.state_at(origin, z, float(t)))[0]
                         for t in np.atleast_1d(times)])


def nominal_duration(transition):
    """
    Longest nominal plan duration of the library (s), for path previews.

    Parameters
    ----------
    transition : RecedingHorizonTransition
        A built transition.

    Returns
    -------
    float

    """
    finite = transition.nominal_tf[np.isfinite(transition.nominal_tf)]
    return float(np.max(finite)) if finite.size else math.nan
