"""
One manifest row -> the result rows of its movements: the batch fit's only view of the fit.

``ocr fit-batch`` (:mod:`ocr_nodes.commands.fit_batch`) fits many bags on a Dask cluster;
its engine, manifest and results modules never look inside a
:class:`~ocr_nodes.core.ioc.fit.FitResult`. Everything they need of the fit of thesis
ch. 3 goes through this module:

* :func:`fit_row` reads one bag (:func:`ocr_nodes.core.files.bags.read_skeleton_bag`),
  fits it (:func:`ocr_nodes.core.ioc.track.fit_track`) and returns one flat dict per fitted
  movement with the columns ``FIT_COLUMNS``; a bad row or bag is a failure dict (``success``
  false, ``error`` and ``message`` saying why), never an exception;
* :func:`check_row` tells a bad row before any bag is read (the same check :func:`fit_row`
  makes first);
* :func:`failure` is the dict of a row that produced no fit;
* :func:`warm_up` builds what the fits need once per worker process.

The fit is deterministic for every method (``'ml'`` is budgeted by iterations and forward
solves, never by the clock), so the engines give identical rows. ``FIT_VERSION`` is part of
every row's input key (:func:`ocr_nodes.core.batch.results.input_key`): bump it when the
fit's answer changes, so that a resumed batch refits instead of keeping stale rows.
"""
import math
import time

#: version of the fit as the batch records it (part of the input key of every row)
FIT_VERSION = 2

#: error kinds of a failed row (None for a successful one): the row's own values, its bag,
#: the fit, an unexpected exception in the fit, the engine (task lost with its worker:
#: retried on a rerun)
ERROR_KINDS = ('input', 'bag', 'fit', 'internal', 'engine')

#: (name, type) of the columns a fit adds to its manifest row, in RESULTS order.
#: movement_index: index of the fitted movement in the row's window (0-based; empty for a
#: whole window); movements: how many the window held; segment_start/segment_end: seconds
#: from the bag start; tf: the movement's duration t_f (s); residual_*: RMS residuals of
#: eqs. (3.3)-(3.6) at the estimate; relative_residual: the fit's misfit over a still
#: arm's; converged/solves: of 'ml' (empty for the linear methods); warnings: '; '-joined;
#: model_height/model_mass: the subject the arm model was built for (m, kg; from the track
#: unless the row gives them).
FIT_COLUMNS = (
    ('method', str), ('movement_index', int), ('movements', int),
    ('success', bool), ('error', str), ('message', str),
    ('log10_wp', float), ('log10_wv', float), ('cluster', int),
    ('tf', float), ('segment_start', float), ('segment_end', float), ('frames', int),
    ('residual_state', float), ('residual_costate', float), ('residual_control', float),
    ('residual_terminal', float), ('relative_residual', float), ('condition_number', float),
    ('wp_identifiable', bool), ('wv_identifiable', bool), ('converged', bool),
    ('solves', int), ('warnings', str),
    ('model_height', float), ('model_mass', float), ('fit_ms', float),
)


def failure(row, message, error, fit_ms=None):
    """
    Return the result dict of a row that produced no fit.

    Parameters
    ----------
    row : dict
        The manifest row (:func:`ocr_nodes.core.batch.manifest.read_manifest`).
    message : str
        What went wrong, for a person.
    error : str
        One of ``ERROR_KINDS``.
    fit_ms : float, optional
        Time spent before the failure, ms.

    Returns
    -------
    dict
        The row's keys, then every ``FIT_COLUMNS`` name (None where nothing was computed).

    """
    out = dict(row)
    out.update({name: None for name, _ in FIT_COLUMNS})
    out.update({'method': row.get('method'), 'movement_index': None, 'movements': 0,
                'success': False, 'error': error, 'message': str(message),
                'fit_ms': fit_ms})
    return out


def check_row(row):
    """
    Problem of a row found without reading its bag, or None.

    Parameters
    ----------
    row : dict
        Manifest row; ``problem`` (set by the manifest reader) is reported first.

    Returns
    -------
    str or None
        The first problem: the manifest's, an unknown action or method, a target of the
        wrong size.

    """
    if row.get('problem'):
        return row['problem']
    from ocr_nodes.core.ioc.defaults import METHODS
    from ocr_nodes.core.ioc.fit import ACTIONS
    action = row.get('action')
    if action not in ACTIONS:
        return f'unknown action {action!r}; expected one of {list(ACTIONS)}'
    method = row.get('method')
    if method is not None and method not in METHODS:
        return f'unknown method {method!r}; expected one of {list(METHODS)}'
    try:
        _target(row)
    except ValueError as exc:
        return str(exc)
    return None


def _target(row):
    """Target (3,) in the body frame; a punch's target_y may be empty (the planar arm)."""
    values = [row.get('target_x'), row.get('target_y'), row.get('target_z')]
    if row.get('action') == 'punch' and values[1] is None:
        values[1] = 0.0
    if any(v is None or not math.isfinite(v) for v in values):
        raise ValueError(f'target must be 3 finite numbers (body frame, m), got {values}')
    return values


def warm_up(actions, method=None):
    """
    Build what the fits of the actions need, once per worker process, by fitting one motion.

    A simulated forward-optimal motion of each action (default subject) is fitted with the
    batch's method, so that the models, the estimators, their compiled functions, the cluster
    map and the bag reader's type store exist before the first row (the first fit of a fresh
    process otherwise takes ~0.7 s, the others ~30 ms). Rows of other subjects (a height
    from the track is rounded to 1 cm) build their models on first use (cached).

    Parameters
    ----------
    actions : iterable of str
        Actions of the manifest ('reach', 'punch'); unknown names are skipped.
    method : str, optional
        Estimator of the batch (default: the fit's default).

    Returns
    -------
    int
        ``FIT_VERSION`` of this worker (the client checks it against its own).

    """
    from ocr_nodes.core.files.bags import typestore
    from ocr_nodes.core.ioc.defaults import DEFAULT_HEIGHT_M, DEFAULT_MASS_KG, DEFAULT_METHOD
    from ocr_nodes.core.ioc.fit import ACTIONS, FitError
    from ocr_nodes.core.ioc.track import fit_track
    from ocr_nodes.core.sim.cubic_motion import optimal_motion
    from ocr_nodes.core.sim.tracker import skeleton_track
    typestore()
    for action in sorted(set(actions) & set(ACTIONS)):
        _, motion, target, arm = optimal_motion(action, 3.0, 1.5, DEFAULT_HEIGHT_M,
                                                DEFAULT_MASS_KG)
        track, hold = skeleton_track(arm, motion, 30.0)
        try:
            fit_track(track, action, target, height=DEFAULT_HEIGHT_M, mass=DEFAULT_MASS_KG,
                      start=hold, end=hold + motion.tf, movement='window',
                      method=method or DEFAULT_METHOD)
        except FitError:   # the rows will say what is wrong; warming up is best effort
            pass
    return FIT_VERSION


def fit_row(row, all_movements=False):
    """
    Fit the bag of one manifest row; one result dict per fitted movement.

    Parameters
    ----------
    row : dict
        Manifest row: ``bag_path`` (the bag as the worker sees it), ``action``,
        ``target_x/y/z`` (body frame, m), optional ``topic``, ``body_id``, ``height`` (m),
        ``mass`` (kg), ``start``/``end`` (s from the bag start; None or 0 = the whole bag),
        ``movement`` (None = 'auto'; see :func:`ocr_nodes.core.ioc.track.pick_movement`),
        ``method``; other keys are copied into every result.
    all_movements : bool
        Fit every movement found in the window
        (:func:`ocr_nodes.core.ioc.track.fit_all_movements`) rather than the row's
        ``movement`` (:func:`ocr_nodes.core.ioc.track.fit_track`).

    Returns
    -------
    list of dict
        The row's keys plus ``FIT_COLUMNS``; a single :func:`failure` dict when the row or
        its bag cannot be fitted. Never raises.

    """
    t_start = time.perf_counter()

    def elapsed_ms():
        return (time.perf_counter() - t_start) * 1e3

    problem = check_row(row)
    if problem:
        return [failure(row, problem, 'input', elapsed_ms())]
    from ocr_nodes.core.files.bags import BagError, read_skeleton_bag
    from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD
    from ocr_nodes.core.ioc.fit import FitError
    from ocr_nodes.core.ioc.track import fit_all_movements, fit_track, parse_movement
    method = row.get('method') or DEFAULT_METHOD
    try:
        track = read_skeleton_bag(row.get('bag_path') or row['bag'],
                                  topic=row.get('topic') or None,
                                  body_id=row.get('body_id') or None)
    except BagError as exc:
        return [failure(row, exc, 'bag', elapsed_ms())]
    except Exception as exc:  # rosbags raises several types for unreadable bags
        return [failure(row, f'cannot read the bag: {exc!r}', 'bag', elapsed_ms())]
    options = {'height': row.get('height') or None, 'mass': row.get('mass') or None,
               'start': float(row.get('start') or 0.0), 'end': float(row.get('end') or 0.0),
               'method': method}
    try:
        if all_movements:
            results = fit_all_movements(track, row['action'], _target(row), **options)
            if not results:
                return [failure(row, 'no movement found in the window', 'fit', elapsed_ms())]
        else:
            results = [fit_track(track, row['action'], _target(row),
                                 movement=parse_movement(row.get('movement')), **options)]
    except (FitError, ValueError) as exc:
        return [failure(row, exc, 'fit', elapsed_ms())]
    except Exception as exc:  # a bug in the fit is one failed row, not a lost batch
        return [failure(row, f'internal error: {exc!r}', 'internal', elapsed_ms())]
    return [_result_row(row, method, res) for res in results]


def _result_row(row, method, res):
    """Return the result dict of one fitted movement."""
    d = res.to_dict()
    r, seg, ml = d['residuals'], d['segment'], d.get('ml', {})
    return {
        **row, 'method': method, 'movement_index': seg.get('movement'),
        'movements': len(d['movements']),
        'success': bool(res.success), 'error': None if res.success else 'fit',
        'message': res.message, 'log10_wp': d['log10_wp'], 'log10_wv': d['log10_wv'],
        'cluster': d['cluster'], 'tf': d['tf'], 'segment_start': seg.get('start_s'),
        'segment_end': seg.get('end_s'), 'frames': d['frames'],
        'residual_state': r.get('state'), 'residual_costate': r.get('costate'),
        'residual_control': r.get('control'), 'residual_terminal': r.get('terminal'),
        'relative_residual': d.get('relative_residual'),
        'condition_number': d['condition_number'],
        'wp_identifiable': d['wp_identifiable'], 'wv_identifiable': d['wv_identifiable'],
        'converged': ml.get('converged'), 'solves': ml.get('solves'),
        'warnings': '; '.join(d['warnings']),
        'model_height': d['subject'].get('height_m'),
        'model_mass': d['subject'].get('mass_kg'), 'fit_ms': d['fit_ms'],
    }
