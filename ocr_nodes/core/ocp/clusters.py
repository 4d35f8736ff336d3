"""
Look-up of the shipped trajectory cluster maps (thesis Figs. 2.6 and 2.14).

The sweep (``ocr sweep``) clusters the optimal trajectories of a log10 w_p x log10 w_v grid
with K-means and writes ``config/cluster_map_<action>.json``:

    {"action": ..., "log_wp": [...], "log_wv": [...],
     "labels": [[...]] (len(log_wp) x len(log_wv), -1 where the solver failed), ...}

:func:`lookup_cluster` returns the label of the grid cell nearest to a weight pair (in
log10 coordinates), or None when no map is shipped or the nearest cell failed.
"""
import functools
import json
import os

import numpy as np
from ocr_nodes.core.files.resources import shipped_candidates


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
