"""
Fit a primitive library's cost weights from labelled recordings: chapter 3 feeding chapter 4.

The thesis builds its recognizer's primitives from the weights the estimator found on
people's motion (sec. 4.3 uses the clusters of sec. 3.3). Here each labelled recording
(a skeleton track with a ground-truth mode per frame, e.g. the ModeLabel topic of a bag) is
cut into the runs of one library mode; each run, padded by ``pad_s`` on both sides so that
the movement segmentation sees the rest around it, is fitted by
:func:`~ocr_nodes.core.ioc.track.fit_track` with the mode's action and target (the movement
that ends nearest the target, sec. 3.3.2). A mode's new weights are the medians of
log10 w_p and log10 w_v over its successful fits; a mode with fewer than ``min_fits``
successful fits keeps the library's weights, and the summary says so. Targets, names and
the switching model are the library's.
"""
from dataclasses import dataclass, replace

import numpy as np
from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD
from ocr_nodes.core.ioc.fit import FitError
from ocr_nodes.core.ioc.track import fit_track

#: seconds of track added on both sides of a labelled run before it is fitted
PAD_S = 0.3


@dataclass(frozen=True)
class LabelledTrack:
    """
    A recording with a ground-truth mode per label time.

    Attributes
    ----------
    name : str
        Where it came from (a bag path).
    track : SkeletonTrack
        The skeleton stream.
    label_times : numpy.ndarray, shape (L,)
        Times of the labels, s from the start of the recording (as ``track.times``).
    label_modes : tuple of str
        Mode name of each label (names outside the library, e.g. rest, are not fitted).

    """

    name: str
    track: object
    label_times: np.ndarray
    label_modes: tuple


def labelled_runs(label_times, label_modes, mode_names):
    """
    Cut a label sequence into runs of consecutive labels of one library mode.

    Parameters
    ----------
    label_times : array_like, shape (L,)
        Label times (s), increasing.
    label_modes : sequence of str
        Mode of each label.
    mode_names : sequence of str
        The library's modes; other labels end a run and start none.

    Returns
    -------
    list of tuple
        (mode name, first label time, last label time) per run, in time order.

    """
    times = np.asarray(label_times, dtype=float)
    known = set(mode_names)
    runs, current = [], None
    for t, mode in zip(times, label_modes):
        if current is not None and mode == current[0]:
            current[2] = float(t)
            continue
        if current is not None:
            runs.append(tuple(current))
        current = [mode, float(t), float(t)] if mode in known else None
    if current is not None:
        runs.append(tuple(current))
    return runs


def fit_library(recordings, library, method=DEFAULT_METHOD, pad_s=PAD_S, min_fits=1,
                height=None, mass=None, progress=None):
    """
    Fit every labelled run of every recording and take each mode's median weights.

    Parameters
    ----------
    recordings : sequence of LabelledTrack
        The labelled recordings.
    library : PrimitiveLibrary
        Modes (action and target of each run's fit) and the weights kept where no fit
        succeeds.
    method : {'ml', 'cubic', 'kkt'}
        Estimator of :func:`fit_track`.
    pad_s : float
        Track added on both sides of a run (s), clipped to the recording.
    min_fits : int
        Successful fits a mode needs for its weights to change.
    height, mass : float, optional
        Subject (None = from the tracked arm, per recording).
    progress : callable, optional
        ``progress(done, total)`` after each run.

    Returns
    -------
    fitted : PrimitiveLibrary
        The library with the fitted weights.
    rows : list of dict
        One per run: recording, mode, window, success, log10 weights, message.
    summary : list of dict
        One per mode: fits, successes, median and interquartile range of the log10
        weights, old and new weights, whether they changed.

    """
    if int(min_fits) < 1:
        raise ValueError('min_fits must be >= 1, got %r' % (min_fits,))
    jobs = []
    for rec in recordings:
        t_end = float(rec.track.times[-1]) if len(rec.track) else 0.0
        for mode, t0, t1 in labelled_runs(rec.label_times, rec.label_modes,
                                          library.mode_names):
            jobs.append((rec, mode, max(t0 - pad_s, 0.0), min(t1 + pad_s, t_end)))
    rows = []
    for k, (rec, mode, start, end) in enumerate(jobs):
        prim = library.primitives[library.index(mode)]
        row = {'recording': rec.name, 'mode': mode, 'start_s': start, 'end_s': end}
        try:
            res = fit_track(rec.track, prim.action, prim.target, height=height, mass=mass,
                            start=start, end=end, method=method)
            row.update(success=bool(res.success), log10_wp=float(res.log10_wp),
                       log10_wv=float(res.log10_wv), tf=float(res.tf), message=res.message)
        except FitError as exc:
            row.update(success=False, log10_wp=float('nan'), log10_wv=float('nan'),
                       tf=float('nan'), message=str(exc))
        rows.append(row)
        if progress is not None:
            progress(k + 1, len(jobs))
    primitives, summary = [], []
    for prim in library.primitives:
        mine = [r for r in rows if r['mode'] == prim.name]
        good = [r for r in mine if r['success']]
        entry = {'mode': prim.name, 'fits': len(mine), 'successful': len(good),
                 'old_log10_wp': float(np.log10(prim.w_p)),
                 'old_log10_wv': float(np.log10(prim.w_v)), 'changed': False}
        if good:
            for key in ('log10_wp', 'log10_wv'):
                values = np.array([r[key] for r in good])
                entry['median_' + key] = float(np.median(values))
                entry['iqr_' + key] = float(np.subtract(*np.percentile(values, [75, 25])))
        if len(good) >= int(min_fits):
            prim = replace(prim, w_p=10.0 ** entry['median_log10_wp'],
                           w_v=10.0 ** entry['median_log10_wv'])
            entry['changed'] = True
        entry['new_log10_wp'] = float(np.log10(prim.w_p))
        entry['new_log10_wv'] = float(np.log10(prim.w_v))
        primitives.append(prim)
        summary.append(entry)
    fitted = replace(library, primitives=tuple(primitives), source='')
    return fitted, rows, summary
