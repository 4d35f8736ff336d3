"""
Inverse optimal control on recorded motion capture: every clip of a folder, fitted whole.

The data the model did not make: a folder of motion-capture clips in the CSV layout of
:mod:`ocr_nodes.core.files.mocap` with ``segments.json`` (``shared/data/mocap``: 25 real
reaches, 5 real jabs). Each clip is fitted from the whole recording (rest, movement, hold,
return) as a user's bag would be: the movement is found on the hand speed, the subject
from the tracked arm. What the annotations add is only for scoring: the annotated onset and
end of the movement (the detected one should lie within two frames) and, for the reaches,
the target, taken at the hand's endpoint (the clips do not record where the targets were:
with the hand ending on its target, w_p has no upper limit; the fits report that as
"w_p at its upper bound"). ``noise_m`` adds tracker noise to every joint.
"""
import pathlib

import numpy as np
from ocr_nodes.core.files.mocap import read_mocap_csv, read_segments
from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD
from ocr_nodes.core.ioc.fit import FitError
from ocr_nodes.core.ioc.track import fit_all_movements, fit_track


def _noisy(track, noise_m, rng):
    if not noise_m:
        return track
    from dataclasses import replace
    from ocr_nodes.core.sim.tracker import gaussian_noise
    return replace(track, positions=gaussian_noise(track.positions, noise_m, rng))


def _row(result, rate, onset_frame, end_frame, **fields):
    """
    Return the table row of one fit, its movement scored against the annotated frames.

    The movement as segmented, not the fitted frames (the fit also takes the slow frames
    around it): its onset and end in frames of ``rate`` minus the annotated ones.
    """
    ml = result.extra.get('ml', {})
    mv = result.movements[result.segment['movement']]
    start, end = (round(mv[k] * rate) for k in ('start_s', 'end_s'))
    return dict(fields, onset_error_frames=start - onset_frame,
                end_error_frames=end - end_frame, log10_wp=float(result.log10_wp),
                log10_wv=float(result.log10_wv),
                success=bool(result.success), cluster=result.cluster,
                converged=ml.get('converged'), at_bound=list(ml.get('at_bound', ())),
                relative_residual=float(result.extra.get('relative_residual', np.nan)),
                segment_start_s=result.segment.get('start_s'),
                segment_end_s=result.segment.get('end_s'), tf=float(result.tf),
                height_m=result.subject.get('height_m'), fit_ms=float(result.fit_ms),
                warnings=list(result.warnings), message=result.message)


def fit_reach_folder(folder, method=DEFAULT_METHOD, noise_m=0.0, rng=None, clips=None):
    """
    Fit every reach clip of a folder from the whole clip.

    Parameters
    ----------
    folder : str or pathlib.Path
        Clips (``<clip>.csv``) with ``segments.json`` (``outward_start_frame``,
        ``outward_end_frame``, ``hand_endpoint_body_m`` per clip).
    method : str
        Estimator.
    noise_m : float
        Gaussian tracker noise per joint coordinate, m.
    rng : numpy.random.Generator, optional
        Source of the noise (needed with ``noise_m``).
    clips : sequence of str, optional
        Only these clips.

    Returns
    -------
    list of dict
        A row per clip: the weights, flags, the detected segment against the annotated
        one (``onset_error_frames``, ``end_error_frames``), timing, the message.

    """
    folder = pathlib.Path(folder)
    segments = read_segments(folder) or []
    rows = []
    for ann in segments:
        if clips is not None and ann['clip'] not in clips:
            continue
        track = _noisy(read_mocap_csv(folder / ann['clip']), noise_m, rng)
        rate = float(ann.get('rate_hz', 1.0 / np.median(np.diff(track.times))))
        try:
            result = fit_track(track, 'reach', ann['hand_endpoint_body_m'], method=method)
        except FitError as exc:
            rows.append({'clip': ann['clip'], 'success': False, 'message': str(exc)})
            continue
        rows.append(_row(result, rate, ann['outward_start_frame'], ann['outward_end_frame'],
                         clip=ann['clip']))
    return rows


def fit_punch_folder(folder, method=DEFAULT_METHOD, noise_m=0.0, rng=None, side='l'):
    """
    Fit every punch of the punch clips of a folder (``segments.json`` with ``punches``).

    Parameters
    ----------
    folder : str or pathlib.Path
        Clips with ``segments.json`` ({'punches': [{'onset_frame', 'full_extension_frame',
        'hand_at_full_extension_body_m', ...}]}, all of one clip ``*.csv``).
    method : str
        Estimator.
    noise_m : float
        Gaussian tracker noise, m.
    rng : numpy.random.Generator, optional
        Source of the noise.
    side : {'r', 'l'}
        The punching arm.

    Returns
    -------
    list of dict
        A row per strike found (outward movements), matched to the nearest annotated punch.

    """
    folder = pathlib.Path(folder)
    ann = read_segments(folder) or {}
    csvs = sorted(folder.glob('*.csv'))
    rows = []
    for path in csvs:
        track = _noisy(read_mocap_csv(path, side=side), noise_m, rng)
        rate = float(ann.get('rate_hz', 30.0))
        for punch in ann.get('punches', []):
            target = punch['hand_at_full_extension_body_m']
            onset = punch['onset_frame'] / rate
            window = (max(0.0, onset - 0.3), punch['full_extension_frame'] / rate + 0.2)
            try:
                found = fit_all_movements(track, 'punch', target, start=window[0],
                                          end=window[1], side=side, method=method)
            except FitError as exc:
                rows.append({'clip': path.name, 'punch': punch['punch'], 'success': False,
                             'message': str(exc)})
                continue
            strikes = [r for r in found if r.segment.get('kind') == 'outward']
            if not strikes:
                rows.append({'clip': path.name, 'punch': punch['punch'], 'success': False,
                             'message': 'no strike found'})
                continue
            best = min(strikes, key=lambda r: abs(r.segment['start_s'] - onset))
            rows.append(_row(best, rate, punch['onset_frame'], punch['full_extension_frame'],
                             clip=path.name, punch=punch['punch'],
                             plane_deg=best.segment.get('punch_plane_deg'),
                             torso_turn_deg=best.segment.get('torso_turn_deg')))
    return rows
