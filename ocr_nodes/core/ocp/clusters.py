"""
Look-up of the shipped trajectory cluster maps (thesis Figs. 2.6 and 2.14).

The sweep (``ocr sweep``) clusters the optimal trajectories of a log10 w_p x log10 w_v grid
with K-means and writes ``config/cluster_map_<action>.json``:

    {"action": ..., "log_wp": [...], "log_wv": [...],
     "labels": [[...]] (len(log_wp) x len(log_wv), -1 where the solver failed), ...}

:func:`lookup_cluster` returns the label of the grid cell nearest to a weight pair (in
log10 coordinates), or None when no map is shipped or the nearest cell failed.
"""
from dataclasses import dataclass
import functools
import hashlib
import json
import os

import numpy as np
from ocr_nodes.core.files.figures import pyplot
from ocr_nodes.core.files.resources import shipped_candidates
from ocr_nodes.core.model.arms import arm_for


class ClusterMapError(ValueError):
    """A cluster map file exists but is malformed."""


def map_paths(action):
    """
    Return the candidate locations of an action's cluster map, most specific first.

    Parameters
    ----------
    action : str
        'reach' or 'punch'.

    Returns
    -------
    list of str
        ``$OCR_CLUSTER_MAP_DIR/cluster_map_<action>.json`` (if set), the source tree's
        ``config/`` and the installed share directory of the ROS package (if found).

    """
    name = f'cluster_map_{action}.json'
    paths = []
    env = os.environ.get('OCR_CLUSTER_MAP_DIR')
    if env:
        paths.append(os.path.join(env, name))
    return paths + shipped_candidates('config', name)


@functools.lru_cache(maxsize=16)
def _load(path, mtime):
    with open(path) as handle:
        data = json.load(handle)
    try:
        log_wp = np.asarray(data['log_wp'], dtype=float)
        log_wv = np.asarray(data['log_wv'], dtype=float)
        labels = np.asarray(data['labels'], dtype=int)
    except (KeyError, TypeError, ValueError) as exc:
        raise ClusterMapError(f'{path}: malformed cluster map ({exc})') from None
    if labels.shape != (log_wp.size, log_wv.size):
        raise ClusterMapError(
            f'{path}: labels have shape {labels.shape}, expected '
            f'({log_wp.size}, {log_wv.size}) = (len(log_wp), len(log_wv))')
    return data.get('action'), log_wp, log_wv, labels


def load_cluster_map(action, path=None):
    """
    Load a cluster map.

    Parameters
    ----------
    action : str
        'reach' or 'punch'.
    path : str, optional
        Explicit file; default the first existing one of :func:`map_paths`.

    Returns
    -------
    tuple or None
        (log_wp (n,), log_wv (m,), labels (n, m)), or None when no file exists.

    Raises
    ------
    ClusterMapError
        The file exists but is malformed or belongs to another action.

    """
    candidates = [path] if path else map_paths(action)
    for candidate in candidates:
        if candidate and os.path.isfile(candidate):
            stored_action, log_wp, log_wv, labels = _load(candidate,
                                                          os.path.getmtime(candidate))
            if stored_action is not None and stored_action != action:
                raise ClusterMapError(f'{candidate}: map of action {stored_action!r}, '
                                      f'not {action!r}')
            return log_wp, log_wv, labels
    return None


def lookup_cluster(action, log_wp, log_wv, path=None):
    """
    Cluster label of the grid cell nearest to (log10 w_p, log10 w_v).

    Parameters
    ----------
    action : str
        'reach' or 'punch'.
    log_wp, log_wv : float
        log10 of the weights of eq. (2.7)/(2.8).
    path : str, optional
        Explicit map file (default: the shipped map, see :func:`map_paths`).

    Returns
    -------
    int or None
        The label of the nearest cell (Euclidean distance in log10 coordinates, ties to
        the lower indices), or None when no map exists or that cell failed (label -1).

    """
    loaded = load_cluster_map(action, path)
    if loaded is None:
        return None
    grid_wp, grid_wv, labels = loaded
    if grid_wp.size == 0 or grid_wv.size == 0:
        return None
    i = int(np.argmin(np.abs(grid_wp - float(log_wp))))
    j = int(np.argmin(np.abs(grid_wv - float(log_wv))))
    label = int(labels[i, j])
    return None if label < 0 else label


FEATURES_DESCRIPTION = (
    'hand displacement from the start, divided by the initial hand-target distance, at {n} '
    'equally spaced points of normalised time t/tf (flattened), then {w} * tf (s); K-means '
    '(scikit-learn, n_init={n_init}, random_state={seed}) on all successful cells of all '
    'subjects; labels ordered by the mean log10 w_p, then log10 w_v, of their members; -1 = '
    'solver failed')


# ---------------------------------------------------------------------- features, K-means
def trajectory_features(record, start_hand, target, n_samples=25, duration_weight=1.0):
    """
    Feature vector of one optimal trajectory (see the module docstring).

    Parameters
    ----------
    record : dict
        Cache record with ``t`` (M,), ``hand`` (M, d) and ``tf``.
    start_hand : array_like
        Hand position at t = 0, (d,) m.
    target : array_like
        Target hand position, (d,) m.
    n_samples : int
        Points of normalised time.
    duration_weight : float
        Weight of the duration tf (1/s).

    Returns
    -------
    numpy.ndarray
        ``(n_samples * d + 1,)`` features.

    """
    t = np.asarray(record['t'], dtype=float)
    hand = np.asarray(record['hand'], dtype=float)
    start_hand = np.asarray(start_hand, dtype=float)
    scale = float(np.linalg.norm(np.asarray(target, dtype=float) - start_hand))
    tf = float(record['tf'])
    tau = np.linspace(0.0, 1.0, n_samples)
    s = t / tf
    disp = (hand - start_hand) / scale
    sampled = np.stack([np.interp(tau, s, disp[:, d]) for d in range(disp.shape[1])], axis=-1)
    return np.concatenate([sampled.ravel(), [duration_weight * tf]])


@functools.lru_cache(maxsize=16)
def _arm(action, height, mass):
    """Return the arm of a subject, built once (its numpy kinematics are what is used)."""
    return arm_for(action, height, mass)


def start_hand_position(action, height, mass, start):
    """Hand position of the start state for a subject (3D arm for reach, planar for punch)."""
    arm = _arm(action, float(height), float(mass))
    return arm.fk(np.asarray(start[:arm.nq], dtype=float))


@dataclass(frozen=True)
class Clustering:
    """
    K-means result over all successful cells of a sweep.

    Attributes
    ----------
    labels : numpy.ndarray
        (n_subjects, n_wp, n_wv) int labels, -1 where the solver failed.
    k : int
        Number of clusters.
    variance_curve : tuple of float
        Normalised within-cluster variance for 1..k_max clusters (Fig. 2.7).
    subject_agreement : float
        Fraction of weight cells (solved for every subject) where all subjects share the
        label of the first subject.
    features : numpy.ndarray
        (n_ok, n_features) features of the successful cells.

    """

    labels: np.ndarray
    k: int
    variance_curve: tuple
    subject_agreement: float
    features: np.ndarray


def cluster_sweep(run_or_records, spec, k=None, k_max=10, n_samples=25, duration_weight=1.0,
                  random_state=0, n_init=10, threshold=0.05):
    """
    Cluster the optimal trajectories of a sweep with K-means (sec. 2.2.3).

    Parameters
    ----------
    run_or_records : SweepRun or list of dict
        Records in the order of ``spec.cells()``.
    spec : SweepSpec
        The sweep.
    k : int or None
        Number of clusters; None = the fewest clusters whose normalised within-cluster
        variance is below ``threshold`` (the thesis's criterion, Fig. 2.7).
    k_max : int
        Largest number of clusters of the variance curve.
    n_samples, duration_weight : int, float
        Feature definition, :func:`trajectory_features`.
    random_state, n_init : int
        scikit-learn KMeans settings (fixed: the result is reproducible).
    threshold : float
        Variance fraction for the automatic choice of k.

    Returns
    -------
    Clustering
        Labels on the grid of every subject and the variance curve.

    """
    from sklearn.cluster import KMeans
    records = getattr(run_or_records, 'records', run_or_records)
    cells = spec.cells()
    if len(records) != len(cells):
        raise ValueError('records do not match the cells of the sweep')
    starts = {(h, m): start_hand_position(spec.action, h, m, spec.start)
              for h, m in spec.subjects}
    ok = [n for n, r in enumerate(records) if r['success']]
    if len(ok) < (k or 1):
        raise ValueError(f'only {len(ok)} successful cells for k = {k} clusters')
    feats = np.array([trajectory_features(records[n], starts[(cells[n].height,
                                                              cells[n].mass)],
                                          spec.target, n_samples, duration_weight)
                      for n in ok])
    total = float(np.sum((feats - feats.mean(axis=0)) ** 2))
    curve = []
    for kk in range(1, min(k_max, len(ok)) + 1):
        km = KMeans(n_clusters=kk, random_state=random_state, n_init=n_init).fit(feats)
        curve.append(float(km.inertia_) / total if total > 0 else 0.0)
    if k is None:
        k = next((kk for kk, v in enumerate(curve, start=1) if v < threshold), len(curve))
    km = KMeans(n_clusters=k, random_state=random_state, n_init=n_init).fit(feats)
    raw = km.labels_
    # canonical order: by mean log10 w_p, then mean log10 w_v of the members
    order = sorted(range(k), key=lambda c: (
        np.mean([cells[ok[n]].log_wp for n in np.flatnonzero(raw == c)]),
        np.mean([cells[ok[n]].log_wv for n in np.flatnonzero(raw == c)])))
    relabel = {old: new for new, old in enumerate(order)}
    shape = (len(spec.subjects), len(spec.log_wp), len(spec.log_wv))
    labels = -np.ones(shape, dtype=int)
    subject_index = {(float(h), float(m)): s for s, (h, m) in enumerate(spec.subjects)}
    for n, lab in zip(ok, raw):
        c = cells[n]
        labels[subject_index[(c.height, c.mass)], c.i, c.j] = relabel[int(lab)]
    solved_all = np.all(labels >= 0, axis=0)
    same = np.all(labels == labels[:1], axis=0) & solved_all
    agreement = float(same.sum() / solved_all.sum()) if solved_all.any() else float('nan')
    return Clustering(labels=labels, k=k, variance_curve=tuple(curve),
                      subject_agreement=agreement, features=feats)


def cluster_map(spec, clustering, n_samples=25, duration_weight=1.0, n_init=10,
                random_state=0, extra=None):
    """
    JSON-serialisable cluster map of the first subject of the sweep.

    Parameters
    ----------
    spec : SweepSpec
        The sweep.
    clustering : Clustering
        Result of :func:`cluster_sweep`.
    n_samples, duration_weight, n_init, random_state : int, float
        Settings used, for the description.
    extra : dict, optional
        More entries (timings, command line).

    Returns
    -------
    dict
        ``{"action", "log_wp", "log_wv", "labels" (len(log_wp) x len(log_wv)), "k",
        "subject", "target", "start", "features", ...}``.

    """
    height, mass = spec.subjects[0]
    out = {
        'action': spec.action,
        'log_wp': list(spec.log_wp),
        'log_wv': list(spec.log_wv),
        'labels': clustering.labels[0].tolist(),
        'k': int(clustering.k),
        'subject': {'height_m': float(height), 'mass_kg': float(mass)},
        'target': list(spec.target),
        'start': list(spec.start),
        'features': FEATURES_DESCRIPTION.format(n=n_samples, w=duration_weight, n_init=n_init,
                                                seed=random_state),
        'n_points': int(spec.n_points),
        'solver_version': spec.solver_tag,
        'subjects': [{'height_m': float(h), 'mass_kg': float(m)} for h, m in spec.subjects],
        'labels_by_subject': clustering.labels.tolist(),
        'subject_agreement': clustering.subject_agreement,
        'variance_curve': list(clustering.variance_curve),
    }
    if extra:
        out.update(extra)
    return out


def _json_rows(value, indent):
    """JSON of a value with nested lists of numbers kept one innermost row per line."""
    if isinstance(value, list) and value and isinstance(value[0], list):
        pad = ' ' * (indent + 1)
        inner = f',\n{pad}'.join(_json_rows(v, indent + 1) for v in value)
        return f'[\n{pad}{inner}\n{" " * indent}]'
    return json.dumps(value)


def write_cluster_map(path, cmap):
    """
    Write a cluster map as JSON, one key per line and one grid row per line.

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    cmap : dict
        Cluster map (:func:`cluster_map`).

    """
    lines = [f' {json.dumps(key)}: {_json_rows(value, 1)}' for key, value in cmap.items()]
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write('{\n' + ',\n'.join(lines) + '\n}\n')


def plot_cluster_map(cmap, path, records=None):
    """
    Plot the cluster map (Figs. 2.6 / 2.14) and the variance curve (Fig. 2.7) to a PNG.

    Parameters
    ----------
    cmap : dict
        Cluster map (:func:`cluster_map`).
    path : str or os.PathLike
        Output PNG.
    records : list of dict, optional
        Records of the map subject in grid order; when given, a third panel shows the
        hand paths coloured by cluster.

    """
    plt = pyplot()

    labels = np.asarray(cmap['labels'])
    log_wp = np.asarray(cmap['log_wp'])
    log_wv = np.asarray(cmap['log_wv'])
    markers = 'osD^vP*Xh<>p'
    colours = plt.get_cmap('tab10')
    panels = 3 if records else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 5.0))
    ax = axes[0]
    for c in range(int(cmap['k'])):
        ii, jj = np.nonzero(labels == c)
        ax.scatter(log_wp[ii], log_wv[jj], marker=markers[c % len(markers)],
                   color=colours(c % 10), s=55, label=f'cluster {c}')
    ii, jj = np.nonzero(labels < 0)
    if len(ii):
        ax.scatter(log_wp[ii], log_wv[jj], marker='x', color='k', s=40, label='failed')
    ax.set_xlabel('log10 w_p')
    ax.set_ylabel('log10 w_v')
    subject = cmap['subject']
    ax.set_title(f"{cmap['action']}: K-means, k = {cmap['k']} "
                 f"(H = {subject['height_m']} m, m = {subject['mass_kg']} kg)", fontsize=9)
    ax.legend(fontsize=7, loc='upper center', bbox_to_anchor=(0.5, -0.13), ncol=4,
              frameon=False)
    ax.grid(alpha=0.3)
    ax = axes[1]
    curve = cmap.get('variance_curve', [])
    ax.plot(np.arange(1, len(curve) + 1), curve, 'o-k')
    ax.axhline(0.05, color='grey', ls='--', lw=0.8)
    ax.set_xlabel('number of clusters')
    ax.set_ylabel('normalised within-cluster variance')
    agreement = cmap.get('subject_agreement')
    extra = '' if agreement is None else (f'\nsame label for all {len(cmap["subjects"])} '
                                          f'subjects in {100 * agreement:.0f} % of cells')
    ax.set_title('evaluation of clusters (cf. Fig. 2.7)' + extra, fontsize=9)
    ax.grid(alpha=0.3)
    if records:
        ax = axes[2]
        flat = labels.ravel()
        for rec, lab in zip(records, flat):
            if lab < 0 or not rec['hand']:
                continue
            hand = np.asarray(rec['hand'])
            xy = (hand[:, 0], hand[:, 2]) if hand.shape[1] == 3 else (hand[:, 0], hand[:, 1])
            ax.plot(*xy, color=colours(int(lab) % 10), lw=0.8, alpha=0.8)
        target = cmap['target']
        tx, tz = (target[0], target[2]) if len(target) == 3 else (target[0], target[1])
        ax.plot(tx, tz, 'o', ms=10, mfc='lightgrey', mec='k')
        ax.set_xlabel('x (m)')
        ax.set_ylabel('z (m)')
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_title('optimal hand paths (x-z), by cluster', fontsize=9)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ the map of a fit
#: a map applies to a fit whose start hand, target (m) and height (m) are this close to its
#: own (its subjects' range of heights, widened by this)
MAP_TOLERANCE_M = 0.03
#: and whose mass lies within its subjects' range widened by this, kg
MAP_MASS_TOLERANCE_KG = 10.0
#: the weight grid of a map built for a fit (log10 w_p, log10 w_v: start, stop, step)
BUILT_MAP_GRID = {'reach': ((0.0, 4.0, 0.5), (0.0, 3.0, 0.5)),
                  'punch': ((0.0, 6.0, 0.5), (-1.0, 6.0, 0.5))}


def _load_map_file(path):
    with open(path) as handle:
        return json.load(handle)


def map_applies(cmap, action, height, mass, start, target):
    """
    Whether a cluster map was built for a fit's subject, start and target.

    The clusters of the thesis's maps (Figs. 2.6, 2.14) are shapes of the optimal motion
    from one start to one target: they tell nothing about a motion elsewhere.

    Parameters
    ----------
    cmap : dict
        The map (the JSON of :func:`cluster_map`).
    action : str
        'reach' or 'punch'.
    height, mass : float
        The fit's subject.
    start : array_like
        The fit's start state (q0, qd0) (2 nq,).
    target : array_like
        The fit's target (3 for the 3D arm, (x, z) for the planar arm), m.

    Returns
    -------
    tuple
        (bool, reason when it does not apply).

    """
    subjects = cmap.get('subjects') or [cmap.get('subject', {})]
    heights = [float(s['height_m']) for s in subjects]
    masses = [float(s['mass_kg']) for s in subjects]
    if not min(heights) - MAP_TOLERANCE_M <= height <= max(heights) + MAP_TOLERANCE_M:
        return False, (f'the map is for subjects of {min(heights):.2f}-{max(heights):.2f} m, '
                       f'this one is {height:.2f} m')
    if not min(masses) - MAP_MASS_TOLERANCE_KG <= mass <= max(masses) + MAP_MASS_TOLERANCE_KG:
        return False, f'the map is for {min(masses):g}-{max(masses):g} kg, this is {mass:g}'
    target = np.asarray(target, dtype=float)
    map_target = np.asarray(cmap['target'], dtype=float)
    if map_target.shape != target.shape or np.linalg.norm(map_target - target) > \
            MAP_TOLERANCE_M:
        return False, f'the map is for the target {np.round(map_target, 3).tolist()} m'
    here = start_hand_position(action, height, mass, start)
    there = start_hand_position(action, height, mass, cmap['start'])
    if np.linalg.norm(here - there) > MAP_TOLERANCE_M:
        return False, 'the map is for another start posture'
    return True, ''


def _map_problem(start, target):
    """Return the problem of a built map: the start at rest to 0.01 rad, target to 1 cm."""
    start = np.asarray(start, dtype=float)
    nq = start.size // 2
    return (tuple(np.r_[np.round(start[:nq], 2), np.zeros(nq)].tolist()),
            tuple(np.round(np.asarray(target, dtype=float), 2).tolist()))


def built_map_path(action, height, mass, start, target):
    """Return the cache file of the map built for a subject, start and target."""
    from ocr_nodes.core.codegen import cache_dir
    start, target = _map_problem(start, target)
    key = json.dumps([action, round(float(height), 2), round(float(mass), 1), start, target])
    name = f'cluster_map_{action}_{hashlib.sha1(key.encode()).hexdigest()[:12]}.json'
    return os.path.join(cache_dir(), 'cluster_maps', name)


def build_cluster_map(action, height, mass, start, target, k=None):
    """
    Sweep the weight grid for one subject, start and target; cluster; cache the map.

    Parameters
    ----------
    action : str
        'reach' or 'punch'.
    height, mass : float
        Subject.
    start : array_like
        Start state (its velocities are set to zero: the maps start at rest), rounded to
        0.01 rad.
    target : array_like
        Target, rounded to 1 cm.
    k : int, optional
        Clusters (default: the shipped map's, else the thesis's variance criterion).

    Returns
    -------
    dict
        The map, also written to :func:`built_map_path`.

    """
    from ocr_nodes.core.ocp.sweep import grid_axis, run_sweep, SweepSpec
    start, target = _map_problem(start, target)
    path = built_map_path(action, height, mass, start, target)
    if os.path.isfile(path):
        return _load_map_file(path)
    wp_axis, wv_axis = BUILT_MAP_GRID[action]
    spec = SweepSpec(action=action, log_wp=grid_axis(*wp_axis), log_wv=grid_axis(*wv_axis),
                     subjects=((round(float(height), 2), round(float(mass), 1)),),
                     start=start, target=target)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if k is None:
        shipped = next((p for p in map_paths(action) if os.path.isfile(p)), None)
        k = int(_load_map_file(shipped)['k']) if shipped else None
    run = run_sweep(spec, path[:-5] + '.jsonl', jobs=1, progress=None)
    cmap = cluster_map(spec, cluster_sweep(run, spec, k=k))
    write_cluster_map(path, cmap)
    return cmap


def cluster_of_fit(action, log_wp, log_wv, height, mass, start, target, build=False):
    """
    Return the cluster of a fitted weight pair on a map built for its problem.

    The shipped map when it applies (:func:`map_applies`), else one built before for this
    subject, start and target (:func:`build_cluster_map`), else, with ``build``, one built
    now (a coarse sweep: seconds); an estimate outside the map's grid has no cluster.

    Parameters
    ----------
    action : str
        'reach' or 'punch'.
    log_wp, log_wv : float
        The estimate.
    height, mass : float
        Subject.
    start : array_like
        Start state of the fitted motion.
    target : array_like
        Target of the fit.
    build : bool
        Build (and cache) a map when none applies.

    Returns
    -------
    tuple
        (label or None, note saying which map, or why there is none).

    """
    candidates = [p for p in map_paths(action) if os.path.isfile(p)]
    candidates.append(built_map_path(action, height, mass, start, target))
    reason = 'no cluster map is shipped for this action'
    for path in candidates:
        if not os.path.isfile(path):
            continue
        cmap = _load_map_file(path)
        ok, why = map_applies(cmap, action, height, mass, start, target)
        if ok:
            return _on_map(cmap, path, log_wp, log_wv)
        reason = 'no cluster map for this fit: ' + why
    if build:
        cmap = build_cluster_map(action, height, mass, start, target)
        return _on_map(cmap, built_map_path(action, height, mass, start, target), log_wp,
                       log_wv)
    return None, reason


def _on_map(cmap, path, log_wp, log_wv):
    """Label of an estimate on a map, or None off its grid."""
    grid_wp, grid_wv = np.asarray(cmap['log_wp'], float), np.asarray(cmap['log_wv'], float)
    half = [0.5 * float(np.min(np.diff(g))) if g.size > 1 else 0.0 for g in (grid_wp, grid_wv)]
    if not (grid_wp[0] - half[0] <= log_wp <= grid_wp[-1] + half[0]
            and grid_wv[0] - half[1] <= log_wv <= grid_wv[-1] + half[1]):
        return None, (f'the estimate lies off the map ({os.path.basename(path)}: log10 w_p '
                      f'{grid_wp[0]:g}-{grid_wp[-1]:g}, log10 w_v {grid_wv[0]:g}-'
                      f'{grid_wv[-1]:g})')
    label = lookup_cluster(cmap['action'], log_wp, log_wv, path=path)
    return label, f'cluster map {os.path.basename(path)}'
