"""
Sweeps of the cost weights and K-means clustering of the optimal trajectories.

Thesis sec. 2.2.3 and 2.3: the forward optimal control problem (reaching, eq. (2.7), on the
3D arm; punching, eq. (2.8), on the planar arm) is solved on a grid of log10 w_p x log10 w_v
for several subjects (body heights and masses), and the optimal hand trajectories are
clustered with K-means (Figs. 2.6, 2.7 for reaching, Fig. 2.14 for punching). Two weight
vectors are "close" when they fall into the same cluster; the cluster map of the default
subject is shipped in ``config/cluster_map_<action>.json``.

Features of one optimal trajectory (what is clustered): the hand displacement from its
start position, divided by the initial hand-target distance, sampled at ``n_samples``
equally spaced points of the normalised time t / tf (flattened), followed by
``duration_weight * tf`` (tf in s). Scaling by the initial distance makes trajectories of
subjects with different arm lengths comparable (as the scaled position error of Fig. 2.2 and
Table 2.1); normalised time with the duration keeps the velocity profile.

The sweep is resumable: each solved cell is appended as one JSON line to a cache file, keyed
by the action, the subject, the two log-weights and a fingerprint of the problem (start,
target, number of grid points); a rerun skips the cells it finds. Cells are solved in
parallel worker processes, each of which builds its solver once per subject.
"""
from dataclasses import asdict, dataclass, field
import functools
import hashlib
import json
import math
import multiprocessing
import os
import sys
import time

import numpy as np
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.ocp.costs import weights_from_log10


# Default problems. Reach (3D arm, q = thz, thy, thx, the): from the arm hanging at rest
# at the side (an equilibrium, so that "no movement" costs nothing, as for w_p < 1 in
# sec. 2.2.3) to a target in front of the body below shoulder height, 0.63 m from the
# start hand position for the default subject (thesis: targets 60-70 cm away). Punch
# (planar arm, q = th1, th2): from a guard (upper arm 100 degrees below the backward
# horizontal, i.e. 10 degrees forward of vertical, elbow flexed 140 degrees, hand at the chin)
# to a target straight ahead at shoulder height.
DEFAULT_REACH_START = (0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0)
DEFAULT_REACH_TARGET = (0.35, -0.1, -0.25)
DEFAULT_PUNCH_START = (math.radians(100.0), math.radians(140.0), 0.0, 0.0)
DEFAULT_PUNCH_TARGET = (0.6, 0.0)

#: the sources (below ``ocr_nodes/core``) whose code decides a sweep's solutions: a cached
#: cell is reused only when they are unchanged (:func:`solver_version`)
SOLVER_SOURCES = ('ocp/cubic.py', 'ocp/newton.py', 'ocp/starts.py', 'ocp/path_bounds.py',
                  'ocp/costs.py', 'model/base.py', 'model/arm3d.py', 'model/arm2d.py',
                  'model/lagrangian.py', 'model/anthropometrics.py', 'codegen.py')


@functools.lru_cache(maxsize=1)
def solver_version():
    """
    Hash of the sources of the forward solver and the arm models (computed once).

    Returns
    -------
    str
        12 hex digits of the SHA-1 of :data:`SOLVER_SOURCES` in ``ocr_nodes/core``.

    """
    digest = hashlib.sha1()
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for name in SOLVER_SOURCES:
        path = os.path.join(here, name)
        digest.update(name.encode())
        if os.path.exists(path):
            with open(path, 'rb') as handle:
                digest.update(handle.read())
    return digest.hexdigest()[:12]


def grid_axis(start, stop, step):
    """
    Inclusive, evenly spaced axis of log10 weights.

    Parameters
    ----------
    start, stop, step : float
        First value, last value (included when on the grid) and spacing (> 0).

    Returns
    -------
    tuple of float
        Values rounded to 9 decimals, so that cache keys are reproducible.

    """
    if not step > 0.0:
        raise ValueError(f'step must be positive, got {step}')
    if stop < start:
        raise ValueError(f'empty axis {start}..{stop}')
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    return tuple(round(start + i * step, 9) for i in range(count))


def default_problem(action):
    """
    Return the default start state and target of an action.

    Parameters
    ----------
    action : str
        'reach' or 'punch'.

    Returns
    -------
    tuple
        ``(start, target)``: start state x0 (2 nq,) and target hand position, m.

    """
    if action == 'reach':
        return DEFAULT_REACH_START, DEFAULT_REACH_TARGET
    if action == 'punch':
        return DEFAULT_PUNCH_START, DEFAULT_PUNCH_TARGET
    raise ValueError(f"unknown action {action!r}; expected 'reach' or 'punch'")


@dataclass(frozen=True)
class SweepCell:
    """One grid cell: subject and log10 weights, with its indices on the grid."""

    action: str
    height: float
    mass: float
    log_wp: float
    log_wv: float
    i: int
    j: int


@dataclass(frozen=True)
class SweepSpec:
    """
    Definition of a sweep: action, weight grid, subjects and the problem solved.

    Attributes
    ----------
    action : str
        'reach' (eq. (2.7), 3D arm) or 'punch' (eq. (2.8), planar arm).
    log_wp, log_wv : tuple of float
        Grid axes of log10 w_p and log10 w_v.
    subjects : tuple of tuple
        ``(height_m, mass_kg)`` pairs; the first is the subject of the cluster map.
    start : tuple of float
        Start state x0 = (q, qd).
    target : tuple of float
        Target hand position c, m.
    n_points : int
        Number of time grid points M of the transcription.
    solver_tag : str
        Version of the solver sources (default: :func:`solver_version` when the spec is
        made; fixed then, so worker processes and a solver file edited during a run do
        not change the cache keys).

    """

    action: str
    log_wp: tuple
    log_wv: tuple
    subjects: tuple
    start: tuple
    target: tuple
    n_points: int = THESIS_GRID_POINTS
    solver_tag: str = ''

    def __post_init__(self):
        default_problem(self.action)  # validates the action
        if not self.solver_tag:
            object.__setattr__(self, 'solver_tag', solver_version())
        if not self.subjects:
            raise ValueError('a sweep needs at least one subject')
        nq = 4 if self.action == 'reach' else 2
        if len(self.start) != 2 * nq or len(self.target) != (3 if nq == 4 else 2):
            raise ValueError(f'{self.action}: start must have {2 * nq} entries and target '
                             f'{3 if nq == 4 else 2}')

    @property
    def fingerprint(self):
        """
        Short hash of what changes the optimal trajectories (not the grid itself).

        Covers the action, start, target, number of grid points and the source of the
        solver and models (``solver_tag``), so a changed solver is not mixed with cached
        results of the old one.
        """
        text = json.dumps([self.action, [round(v, 12) for v in self.start],
                           [round(v, 12) for v in self.target], int(self.n_points),
                           self.solver_tag])
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def cells(self):
        """
        List all cells, grouped by subject.

        Returns
        -------
        list of SweepCell
            ``len(subjects) * len(log_wp) * len(log_wv)`` cells.

        """
        return [SweepCell(self.action, float(h), float(m), float(a), float(b), i, j)
                for h, m in self.subjects
                for i, a in enumerate(self.log_wp)
                for j, b in enumerate(self.log_wv)]

    def key(self, cell):
        """Return the cache key of a cell."""
        return (f'{self.fingerprint}|{cell.action}|{cell.height:.4f}|{cell.mass:.3f}|'
                f'{cell.log_wp:.6f}|{cell.log_wv:.6f}')


def _default_solver_factory(action, height, mass, n_points):
    """Build the forward solver of one subject (imports the solver lazily)."""
    from ocr_nodes.core.model.arms import arm_for
    from ocr_nodes.core.ocp.cubic import CubicOCP
    return CubicOCP(arm_for(action, height, mass), action=action, M=n_points)


def solve_cell(solver, spec, cell, warm=None):
    """
    Solve the forward problem of one cell and return its cache record.

    Parameters
    ----------
    solver : object
        Built forward solver with ``solve(x0, target, w_p, w_v, warm=None)`` returning a
        ForwardSolution (:class:`ocr_nodes.core.ocp.cubic.CubicOCP`).
    spec : SweepSpec
        The sweep.
    cell : SweepCell
        The cell.
    warm : array_like, optional
        Decision vector to start from (the solver's default starts when None).

    Returns
    -------
    dict
        JSON-serialisable record (key, subject, weights, success, message, tf, cost,
        cost terms, solve time, time grid, hand path and the decision vector ``z``).

    """
    w_p, w_v = weights_from_log10(cell.log_wp, cell.log_wv)
    start = time.perf_counter()
    base = {'key': spec.key(cell), **asdict(cell)}
    try:
        sol = solver.solve(np.asarray(spec.start, dtype=float),
                           np.asarray(spec.target, dtype=float), w_p, w_v,
                           warm=None if warm is None else np.asarray(warm, dtype=float))
    except Exception as exc:  # a solver crash is a failed cell, not a failed sweep
        return {**base, 'success': False, 'message': f'{type(exc).__name__}: {exc}',
                'tf': float('nan'), 'cost': float('nan'), 'cost_terms': {},
                'solve_ms': 1e3 * (time.perf_counter() - start), 't': [], 'hand': [],
                'z': []}
    hand = np.asarray(sol.hand, dtype=float)
    t = np.asarray(sol.t, dtype=float)
    ok = (bool(sol.success) and bool(np.all(np.isfinite(hand))) and float(sol.tf) > 0.0
          and bool(np.isfinite(sol.cost)))
    return {
        **base, 'success': ok, 'message': str(sol.message),
        'tf': float(sol.tf), 'cost': float(sol.cost),
        'cost_terms': {k: float(v) for k, v in dict(sol.cost_terms).items()},
        'solve_ms': float(sol.solve_ms), 't': t.tolist(), 'hand': hand.tolist(),
        'z': np.asarray(sol.z, dtype=float).ravel().tolist(),
    }


def _better(new, old, rtol=1e-9):
    """Whether record ``new`` is a successful solve with a clearly lower cost than ``old``."""
    if not new['success']:
        return False
    if not old['success']:
        return True
    return new['cost'] < old['cost'] - rtol * max(1.0, abs(old['cost']))


# ---------------------------------------------------------------------- worker processes
_WORKER = {}


def _worker_init(spec, factory):
    _WORKER.clear()
    _WORKER.update(spec=spec, factory=factory, solvers={})


def _worker_solver(cell):
    solvers = _WORKER['solvers']
    subject = (cell.height, cell.mass)
    if subject not in solvers:  # built once per subject and process
        solvers[subject] = _WORKER['factory'](cell.action, cell.height, cell.mass,
                                              _WORKER['spec'].n_points)
    return solvers[subject]


def _worker_solve(task):
    """Solve one task ``(cell, pass_index, previous_record, warm_starts)``."""
    cell, pass_index, previous, warm_starts = task
    solver = _worker_solver(cell)
    spec = _WORKER['spec']
    t0 = time.perf_counter()
    if previous is None:  # pass 0: the solver's own (cold) starts
        best = solve_cell(solver, spec, cell)
        best['improved'] = True
    else:
        best = dict(previous)
        best['improved'] = False
        for source, z in warm_starts:
            trial = solve_cell(solver, spec, cell, warm=z)
            if _better(trial, best):
                best = trial
                best['improved'] = True
                best['warm_from'] = source
    best['pass'] = pass_index
    best['key'] = _pass_key(spec.key(cell), pass_index)
    best['task_ms'] = 1e3 * (time.perf_counter() - t0)
    return best


def _pass_key(key, pass_index):
    return key if pass_index == 0 else f'{key}|pass{pass_index}'


class ProgressBar:
    """
    Plain text progress bar on a stream (stderr by default), no dependency.

    Parameters
    ----------
    total : int
        Number of items.
    stream : file-like, optional
        Where to draw; ``None`` disables the bar.
    label : str
        Text in front of the bar.

    """

    def __init__(self, total, stream=sys.stderr, label='sweep', width=30):
        self.total = max(int(total), 0)
        self.stream = stream
        self.label = label
        self.width = width
        self.done = 0
        self.failed = 0
        self._start = time.perf_counter()
        self._last_draw = -1.0
        self._tty = bool(getattr(stream, 'isatty', lambda: False)())

    def update(self, n=1, failed=0):
        """Advance by ``n`` items (``failed`` of them failed) and redraw."""
        self.done += n
        self.failed += failed
        if self.stream is None:
            return
        now = time.perf_counter()
        if not self._tty and self.done < self.total and now - self._last_draw < 5.0:
            return  # a log file gets a line every 5 s, a terminal every update
        self._last_draw = now
        frac = self.done / self.total if self.total else 1.0
        filled = int(round(self.width * frac))
        elapsed = now - self._start
        rate = elapsed / self.done if self.done else 0.0
        eta = rate * (self.total - self.done)
        bar = '#' * filled + '.' * (self.width - filled)
        line = (f'{self.label} [{bar}] {self.done}/{self.total} {100 * frac:3.0f}% '
                f'{rate:5.2f} s/cell ETA {int(eta) // 60}:{int(eta) % 60:02d} '
                f'failed {self.failed}')
        self.stream.write('\r' + line if self._tty else line + '\n')
        self.stream.flush()

    def close(self):
        """Finish the line."""
        if self.stream is not None and self._tty:
            self.stream.write('\n')
            self.stream.flush()


def load_cache(path):
    """
    Read a sweep cache (JSON lines); truncated or malformed lines are skipped.

    Parameters
    ----------
    path : str or os.PathLike
        Cache file; a missing file is an empty cache.

    Returns
    -------
    dict
        key -> record (the last record of a key wins).

    """
    records = {}
    if not os.path.exists(path):
        return records
    with open(path, encoding='utf-8') as handle:
        for line in handle:
            line = line.strip()
            if not line:
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue  # e.g. the last line of an interrupted run
            if isinstance(record, dict) and 'key' in record:
                records[record['key']] = record
    return records


@dataclass
class SweepRun:
    """Outcome of :func:`run_sweep`: the records of all cells and the timing."""

    spec: SweepSpec
    records: list
    solved: int
    reused: int
    wall_s: float
    jobs: int
    solve_ms: list = field(default_factory=list)
    cpu_s: float = 0.0


def _neighbour_starts(spec, cells, records, n):
    """Warm starts for cell n: grid neighbours (same subject) and other subjects' solutions."""
    cell = cells[n]
    n_wp, n_wv = len(spec.log_wp), len(spec.log_wv)
    per_subject = n_wp * n_wv
    s = n // per_subject
    out = []
    for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        i, j = cell.i + di, cell.j + dj
        if 0 <= i < n_wp and 0 <= j < n_wv:
            m = s * per_subject + i * n_wv + j
            out.append((f'cell({i},{j})', m))
    for other in range(len(spec.subjects)):
        if other != s:
            out.append((f'subject {other}', other * per_subject + cell.i * n_wv + cell.j))
    own = records[n].get('z') or []
    starts = []
    for source, m in out:
        z = records[m].get('z') or []
        if records[m]['success'] and z and not np.allclose(z, own, rtol=0, atol=1e-9):
            starts.append((source, z))
    return starts


def run_sweep(spec, cache_path, jobs=1, resume=True, progress=sys.stderr,
              solver_factory=_default_solver_factory, passes=3):
    """
    Solve every cell of a sweep, in parallel, appending each result to the cache.

    Pass 0 solves every cell from the solver's default starts. Each further pass
    (continuation) re-solves every cell warm-started from the previous pass's solutions of
    its four grid neighbours and of the same weights for the other subjects, and keeps the
    lowest-cost successful solution; passes stop early when one improves no cell. This
    removes isolated local minima of the multi-start solver; the result does not depend on
    the number of jobs or the order of the solves.

    Parameters
    ----------
    spec : SweepSpec
        The sweep.
    cache_path : str or os.PathLike
        JSON-lines cache; created if missing.
    jobs : int
        Number of worker processes (1 = solve in this process).
    resume : bool
        Reuse the cells (of every pass) found in the cache; if False an existing cache is
        renamed to ``<cache>.bak`` first and everything is solved again.
    progress : file-like or None
        Stream of the progress bar.
    solver_factory : callable
        ``factory(action, height, mass, n_points) -> solver``; must be picklable (a
        module-level function) when ``jobs > 1``.
    passes : int
        Largest number of passes (1 = cold solves only).

    Returns
    -------
    SweepRun
        Final records in the order of ``spec.cells()`` (``pass`` says which pass produced
        each, ``improved`` whether the last pass changed it).

    """
    cache_path = os.fspath(cache_path)
    directory = os.path.dirname(cache_path)
    if directory:
        os.makedirs(directory, exist_ok=True)
    if not resume and os.path.exists(cache_path):
        os.replace(cache_path, cache_path + '.bak')
    cached = load_cache(cache_path)
    cells = spec.cells()
    keys = [spec.key(c) for c in cells]
    start = time.perf_counter()
    solve_ms = []
    solved = reused = 0
    used_jobs = 1
    records = None
    with open(cache_path, 'a+', encoding='utf-8') as out:
        if out.tell() > 0:  # an interrupted run may have left half a line
            out.seek(out.tell() - 1)
            if out.read(1) != '\n':
                out.write('\n')
        for pass_index in range(max(1, int(passes))):
            tasks = []
            for n, cell in enumerate(cells):
                if _pass_key(keys[n], pass_index) in cached:
                    continue
                if pass_index == 0:
                    tasks.append((cell, 0, None, []))
                else:
                    tasks.append((cell, pass_index, records[n],
                                  _neighbour_starts(spec, cells, records, n)))
            reused += len(cells) - len(tasks)
            solved += len(tasks)
            label = f'{spec.action} sweep, pass {pass_index}'
            bar = ProgressBar(len(tasks), stream=progress if tasks else None, label=label)
            for record in _map_tasks(tasks, jobs, spec, solver_factory):
                out.write(json.dumps(record) + '\n')
                out.flush()
                cached[record['key']] = record
                solve_ms.append(record['task_ms'])
                bar.update(1, failed=0 if record['success'] else 1)
            if tasks:
                bar.close()
                used_jobs = max(used_jobs, min(int(jobs), len(tasks)))
            records = [cached[_pass_key(k, pass_index)] for k in keys]
            if pass_index > 0 and not any(r['improved'] for r in records):
                break
    # solver time behind the final records, all passes, also when they came from the cache
    cpu_ms = sum(cached[_pass_key(k, p)].get('task_ms', cached[_pass_key(k, p)]['solve_ms'])
                 for k in keys for p in range(max(1, int(passes)))
                 if _pass_key(k, p) in cached)
    return SweepRun(spec=spec, records=records, solved=solved, reused=reused,
                    wall_s=time.perf_counter() - start, jobs=used_jobs, solve_ms=solve_ms,
                    cpu_s=1e-3 * cpu_ms)


def _map_tasks(tasks, jobs, spec, solver_factory):
    """Yield the records of the tasks, solved here (jobs = 1) or in a process pool."""
    if not tasks:
        return
    jobs = max(1, min(int(jobs), len(tasks)))
    if jobs == 1:
        if _WORKER.get('spec') != spec or _WORKER.get('factory') is not solver_factory:
            _worker_init(spec, solver_factory)
        for task in tasks:
            yield _worker_solve(task)
        return
    # never plain fork: a process that already runs threads (DDS, BLAS, a ROS node in the
    # same interpreter) can deadlock in a forked child; forkserver children start clean
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context('forkserver' if 'forkserver' in methods else 'spawn')
    with ctx.Pool(jobs, initializer=_worker_init, initargs=(spec, solver_factory)) as pool:
        yield from pool.imap_unordered(_worker_solve, tasks, chunksize=1)
