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

The problem, its warm starts and the solvers are apart:

* problem: one ``CubicOCP`` per action, the modes' costs (``targets``, ``w_p``, ``w_v``)
  and the parameter rows of a batch (:meth:`RecedingHorizonTransition.params`);
* warm starts: a particle whose previous plan was for the same mode starts from that plan
  shifted by ``dt`` (``CubicOCP.shift``: same final state, tf - dt); a particle entering a
  mode starts from its lineage's last plan for that mode, or from the mode's nominal plan
  (one cold solve per mode from a reference posture, at construction). Because z is the
  final state and the duration, these are good starts from any nearby state;
* solver tiers (:mod:`ocr_nodes.core.recognition.tiers`): the particles of each action form
  one :class:`~ocr_nodes.core.recognition.tiers.base.ActionBatch`, and the configured tiers
  run on it in order, each solving the particles still open by its own method:
  ``'chord'`` (:class:`~ocr_nodes.core.recognition.tiers.chord.ChordTier`: chord-Newton
  steps from an inherited Newton matrix, the real-time path), ``'newton'``
  (:class:`~ocr_nodes.core.recognition.tiers.newton.NewtonTier`: a few batched projected
  Newton iterations) and ``'exact'``
  (:class:`~ocr_nodes.core.recognition.tiers.exact.ExactTier`: ``CubicOCP.solve_batch`` to
  full tolerance), which must be last: it solves every particle left. :func:`build_tiers`
  builds them from their names (``RecognizerConfig.solver_tiers``); with both the chord and
  the Newton tier, the chord tier also uses the Newton tier for its representatives. The
  orchestration here is only: build a batch per action, run the tiers' ``solve`` in order,
  then their ``finish``, apply and remember the plans.

The memory (last z per mode, start state and mode of the latest plan, the chord tier's
Newton matrix of that plan) travels with each particle through resampling: the filter
reorders it by ancestor. ``info`` reports, per step, the shares of the solves accepted by
each tier, which add up to one: ``chord_share`` (of it, ``borrowed_share`` from another
particle's plan) and ``rescued_share`` (chord solves after a fresh Hessian) for the chord
tier, ``newton_share`` for the Newton tier (the chord tier's representatives included),
``fallback_share`` for the exact tier (``failed_share`` where it failed too); and
``hessian_refresh_share`` (exact Hessians evaluated), ``gradients_per_solve`` and
``solve_ms``.
"""
import time

import numpy as np
from ocr_nodes.core.ocp.path_bounds import path_violation
from ocr_nodes.core.recognition.tiers.base import ActionBatch, COUNTERS
from ocr_nodes.core.recognition.tiers.chord import ChordTier
from ocr_nodes.core.recognition.tiers.exact import ExactTier
from ocr_nodes.core.recognition.tiers.newton import NewtonTier

#: names of the solver tiers, as ``RecognizerConfig.solver_tiers`` selects them
TIER_NAMES = (ChordTier.name, NewtonTier.name, ExactTier.name)


def check_tier_names(names):
    """
    Check a sequence of solver-tier names.

    Parameters
    ----------
    names : sequence of str
        Tier names in the order they run.

    Raises
    ------
    ValueError
        Unless the names are known, distinct, and the last is ``'exact'`` (the tier that
        solves every particle left).

    """
    if isinstance(names, str):
        raise ValueError('solver_tiers must be a sequence of names, e.g. %r, got %r'
                         % (TIER_NAMES, names))
    names = tuple(names)
    unknown = [name for name in names if name not in TIER_NAMES]
    if unknown:
        raise ValueError('unknown solver tier(s) %s (known: %s)'
                         % (', '.join(map(repr, unknown)), ', '.join(TIER_NAMES)))
    if len(set(names)) != len(names):
        raise ValueError('solver tiers must not repeat, got %s' % ', '.join(names))
    if not names or names[-1] != ExactTier.name:
        raise ValueError('the last solver tier must be %r (it solves every particle left), '
                         'got %s' % (ExactTier.name, ', '.join(names) or 'none'))


def action_problems(ocp, library):
    """
    Map each action of a library to its optimal control problem.

    Parameters
    ----------
    ocp : CubicOCP or dict
        One problem for every action, or a dict action -> CubicOCP.
    library : PrimitiveLibrary
        The modes (their actions).

    Returns
    -------
    dict
        Action -> CubicOCP, for the library's actions in sorted order (or the dict given).

    """
    actions = sorted({p.action for p in library.primitives})
    ocps = dict(ocp) if isinstance(ocp, dict) else {a: ocp for a in actions}
    missing = [a for a in actions if a not in ocps]
    if missing:
        raise ValueError('no optimal control problem for action(s) %s' % ', '.join(missing))
    return ocps


def build_tiers(names, ocp, library, chord_steps, newton_iterations, threads=1):
    """
    Build solver tiers from their names (once per recognizer; they compile per action).

    Parameters
    ----------
    names : sequence of str
        Tiers in the order they run (:data:`TIER_NAMES`, ``'exact'`` last).
    ocp : CubicOCP or dict
        The problems, as :func:`action_problems` takes them.
    library : PrimitiveLibrary
        The modes.
    chord_steps : int
        Gradient evaluations per chord solve (the ``'chord'`` tier).
    newton_iterations : int
        Newton iterations per solve (the ``'newton'`` tier; also the chord tier's
        representatives, which it solves when both are configured).
    threads : int
        Threads of the chord tier's solves (``RecognizerConfig.solver_threads``).

    Returns
    -------
    list of SolverTier

    """
    check_tier_names(names)
    ocps = action_problems(ocp, library)
    newton = (NewtonTier(ocps, newton_iterations) if NewtonTier.name in names else None)
    tiers = []
    for name in names:
        if name == ChordTier.name:
            tiers.append(ChordTier(ocps, chord_steps, newton=newton, threads=threads))
        elif name == NewtonTier.name:
            tiers.append(newton)
        else:
            tiers.append(ExactTier(library))
    return tiers


class RecedingHorizonTransition:
    """
    F(x, m) of eq. (4.4) over a batch of particles.

    Parameters
    ----------
    ocp : CubicOCP or dict
        Forward optimal control problem built once for the arm (3D or planar), providing
        ``solve``, ``solve_batch``, ``state_at``, ``shift``, ``layout`` and the compiled
        ``derivatives_rows`` / ``objective_rows``; or a dict action -> CubicOCP when the
        library mixes actions (reach, punch).
    library : PrimitiveLibrary
        The modes (targets ``c`` and weights ``w_p``, ``w_v`` of eq. (2.7)).
    reference_state : array_like, shape (2 nq,)
        Posture from which the nominal plan of each mode is computed (the cold warm start).
    tiers : sequence of SolverTier
        The solver tiers in the order they run (:func:`build_tiers`); the last must be the
        exact tier.
    mode_keys : sequence of str, optional
        The key of each mode's problem in ``ocp`` (a dict); default: the mode's action.
        Modes of one action may plan on different problems (e.g. families of plans,
        ``Recognizer`` with ``plan_path='auto'``).

    """

    def __init__(self, ocp, library, reference_state, tiers, mode_keys=None):
        self.ocps = action_problems(ocp, library)
        self.tiers = tuple(tiers)
        if not self.tiers or not isinstance(self.tiers[-1], ExactTier):
            raise ValueError('the last solver tier must be the exact tier (it solves every '
                             'particle left), got %s'
                             % ', '.join(str(t.name) for t in self.tiers))
        keys = ([p.action for p in library.primitives] if mode_keys is None
                else [str(k) for k in mode_keys])
        if len(keys) != library.n_modes or any(k not in self.ocps for k in keys):
            raise ValueError('mode_keys must name a problem of %s for each of the %d modes, '
                             'got %s' % (sorted(self.ocps), library.n_modes, keys))
        self.mode_ocps = [self.ocps[k] for k in keys]
        self.mode_actions = keys
        #: problem key (the action, unless ``mode_keys``) -> its modes' indices
        self.action_modes = {action: [i for i, a in enumerate(self.mode_actions) if a == action]
                             for action in self.ocps}
        #: problem key -> (K + 1,) bool, True at its modes: ``table[modes]`` is
        #: ``np.isin(modes, action_modes[action])`` without its sort (the last entry, False,
        #: is where the "no plan yet" mode -1 lands)
        self.action_mask = {action: np.isin(np.arange(len(self.mode_actions) + 1), modes)
                            for action, modes in self.action_modes.items()}
        self.library = library
        self.n_modes = library.n_modes
        self.targets = library.targets
        self.w_p = library.position_weights
        self.w_v = library.velocity_weights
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
        for i in range(self.n_modes):
            # builds (or loads) each problem's compiled path check now, not in the first step
            path_violation(self.mode_ocps[i], self.nominal_z[i:i + 1],
                           self.reference_state[None, :])
        self.nz = self.nominal_z.shape[1]
        self.last_info = {}

    def tier(self, name):
        """
        Return the configured tier called ``name``.

        Parameters
        ----------
        name : str
            A tier name (:data:`TIER_NAMES`).

        Returns
        -------
        SolverTier

        """
        for tier in self.tiers:
            if tier.name == name:
                return tier
        raise KeyError('no %r tier in %s' % (name, ', '.join(t.name for t in self.tiers)))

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
            sel = same & self.action_mask[action][modes]
            if np.any(sel):
                warm[sel] = ocp.shift(warm[sel], dt)
        missing = ~np.all(np.isfinite(warm), axis=1)
        warm[missing] = self.nominal_z[modes[missing]]
        return warm

    def params(self, ocp, states, modes):
        """
        Parameter rows p = (x0, c, w_p, w_v) of problems of eq. (4.3) (``CubicOCP.layout``).

        Parameters
        ----------
        ocp : CubicOCP
            The problem of the modes' action.
        states : numpy.ndarray, shape (n, 2 nq)
            Start states x0.
        modes : numpy.ndarray of int, shape (n,)
            Modes (select c, w_p, w_v).

        Returns
        -------
        numpy.ndarray, shape (n, np)

        """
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
            ``solves`` (particles), the tiers' shares of them and ``solve_ms`` (see the
            module docstring).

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
        counts = dict.fromkeys(COUNTERS, 0)
        for action, ocp in self.ocps.items():
            index = np.flatnonzero(finite & self.action_mask[action][modes])
            if index.size == 0:
                continue
            batch = self._batch(action, ocp, index, states, modes, warm, memory, dt)
            for tier in self.tiers:
                tier.solve(batch)
            for tier in self.tiers:
                tier.finish(batch)
            self._store(batch, index, memory, x_next)
            for key in COUNTERS:
                counts[key] += batch.counts[key]
        self.last_info = self._info(counts, n, start)
        return x_next, memory, self.last_info

    def _batch(self, action, ocp, index, states, modes, warm, memory, dt):
        """Collect the problems of the particles ``index`` (all of one action) in this step."""
        if index.size == states.shape[0]:
            # every particle (the common case): views, not copies; the batch's H~ is this
            # step's memory itself, updated in place by the tiers (index is sorted, unique)
            index = slice(None)
        x0, m = states[index], modes[index]
        return ActionBatch(action=action, ocp=ocp, x0=x0, modes=m,
                           params=self.params(ocp, x0, m), warm=warm[index],
                           plan_mode=memory['plan_mode'][index],
                           hess=memory['hess'] if isinstance(index, slice)
                           else memory['hess'][index], dt=dt)

    @staticmethod
    def _store(batch, index, memory, x_next):
        """Apply the batch's plans for dt (eq. (4.4)) and remember them."""
        if batch.hess is not memory['hess']:
            memory['hess'][index] = batch.hess
        x_next[index] = batch.ocp.state_at(batch.x0, batch.z, float(batch.dt))
        memory['z'][index, batch.modes] = batch.z
        memory['origin'][index] = batch.x0
        memory['plan_mode'][index] = batch.modes

    @staticmethod
    def _info(counts, n, start):
        """Shares of the solves per tier (the ``info`` of :meth:`__call__`)."""
        def share(key):
            return counts[key] / n if n else 0.0
        return {'solves': int(n), 'fallback_share': share('fallbacks'),
                'failed_share': share('failures'), 'chord_share': share('chord'),
                'borrowed_share': share('borrowed'), 'rescued_share': share('rescued'),
                'newton_share': share('newton'),
                'hessian_refresh_share': share('refreshed'),
                'gradients_per_solve': share('gradients'),
                'solve_ms': 1e3 * (time.perf_counter() - start)}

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
        return ocp.state_at(origin, z, np.atleast_1d(np.asarray(times, dtype=float)))

    def plan_states(self, memory, times):
        """
        States of every particle's latest plan at several times after its start.

        The plans :meth:`__call__` stored (``origin``, ``plan_mode`` and that mode's ``z``)
        evaluated at each time by ``CubicOCP.state_at``: a folded filter step reads the
        states at its observation times from them (eq. (4.12) over a longer interval).

        Parameters
        ----------
        memory : dict
            Per-particle memory after :meth:`__call__`.
        times : array_like, shape (T,)
            Times after the plans' start (s); clipped to each plan's tf.

        Returns
        -------
        numpy.ndarray, shape (N, T, 2 nq)
            NaN for particles without a plan.

        """
        times = np.atleast_1d(np.asarray(times, dtype=float))
        origin, plan_mode = memory['origin'], memory['plan_mode']
        n = plan_mode.size
        out = np.full((n, times.size, self.state_dim), np.nan)
        for action, ocp in self.ocps.items():
            index = np.flatnonzero(self.action_mask[action][plan_mode])
            if index.size == 0:
                continue
            z = memory['z'][index, plan_mode[index]]
            # every time of every plan at once: (T, n, 2 nq), then particles first
            out[index] = np.swapaxes(ocp.state_at(origin[index], z, times[:, None]), 0, 1)
        return out
