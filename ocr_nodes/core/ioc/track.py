"""
Fit the movements of a recorded track: window, subject, movements, plane of a punch.

The data path of thesis sec. 3.2 for a skeleton stream, before the estimation of
:func:`ocr_nodes.core.ioc.fit.fit_angles`:

1. the window: frames whose bag time lies in [start, end] (both 0 = the whole track; a
   window outside the bag is refused); their time axis is the header stamps when usable,
   else the bag times;
2. the body frame at the shoulder (x forward, y left, z up;
   :mod:`ocr_nodes.core.tracking.bodyframe`), fixed over the window;
3. the subject: the given height, or the one of the tracked arm length, the rule of the
   recognizer (:mod:`ocr_nodes.core.tracking.subject`), with a warning where a tracked
   segment differs from the model's by more than 5 %;
4. the movements in the window, found on the hand speed
   (:mod:`ocr_nodes.core.tracking.segmentation`, as the thesis marks them in Fig. 3.5);
   by default the outward movement that ends nearest the target is fitted, ``movement``
   picks another, ``'window'`` takes the whole window as one movement; t_f is the
   movement's duration;
5. a punch is fitted in its own plane, the vertical plane through the shoulder and the
   hand at full extension: the planar arm of appendix B (eq. (3.12)) in that plane, the
   target projected into it (a target more than 5 cm beside the plane is flagged, never
   silently dropped); a torso that turns by more than 15 degrees during the movement is
   flagged, since the arm models assume a still trunk;
6. joint angles by closed-form inverse kinematics (:mod:`ocr_nodes.core.tracking.ik`), the
   3D arm of appendix A for reaching, then the estimation.
"""
from dataclasses import dataclass, replace
import math
import time

import numpy as np
from ocr_nodes.core.blas import single_thread
from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD, N_POINTS
from ocr_nodes.core.ioc.fit import (ACTIONS, failed_result, fit_angles, FitError, MAX_MISSING,
                                    MIN_FRAMES, models)
from ocr_nodes.core.tracking.bodyframe import arm_points, body_frame, track_joints
from ocr_nodes.core.tracking.ik import arm_angles
from ocr_nodes.core.tracking.segmentation import find_movements, SegmentationConfig
from ocr_nodes.core.tracking.subject import subject_from_points

#: ways to pick the movement of a window: the outward one nearest the target, or the window
MOVEMENT_CHOICES = ('auto', 'window')
#: a turn of the shoulder line beyond this during a movement is flagged, degrees
TORSO_TURN_WARNING_DEG = 15.0
#: a punch target farther than this from the plane of the punch is flagged, m
PLANE_OFFSET_WARNING_M = 0.05
#: a target farther from the shoulder than this share of the model's arm length is refused
REACH_MARGIN = 1.2
#: a movement that lasts more than this factor longer or shorter than the forward model's
#: optimal plan from the movement's tracked start at the estimated weights is flagged: the
#: weights of eq. (2.7) barely change the model's duration (gravity and the arm's inertia
#: set it), so the movement's timing then goes unexplained
TEMPO_WARNING_RATIO = 1.3
#: resolution of a height derived from the track: solvers are built once a centimetre
HEIGHT_RESOLUTION_M = 0.01


@dataclass(frozen=True)
class TrackWindow:
    """
    The frames of a track inside a window that show the arm, in the body frame.

    Attributes
    ----------
    bag_s : numpy.ndarray
        (T,) bag times of the frames (s from the bag start).
    t : numpy.ndarray
        (T,) their measurement times (s; header stamps when usable, else the bag times).
    points : dict
        'shoulder' (the origin), 'elbow', 'wrist', 'hand' -> (T, 3) body-frame positions,
        m; 'hand' is the wrist in frames without a hand joint.
    heading : numpy.ndarray
        (T,) heading of the shoulder line per frame about the vertical, rad.
    frame_source : str
        Joints that fixed the body frame.
    dropped : int
        Frames of the window without the arm (left out).
    duration_s : float
        Length of the window asked for, end - start (s; from its first to its last frame
        when it runs to the end of the track): t_f of a fit of the whole window.

    """

    bag_s: np.ndarray
    t: np.ndarray
    points: dict
    heading: np.ndarray
    frame_source: str
    dropped: int
    duration_s: float


def _time_axis(track, sel):
    """
    Frame times: header stamps (measurement time) unless they agree with the bag times.

    Absolute stamps as float seconds (~1.7e9 s) resolve only ~0.2 us; where they agree
    with the (relative, nanosecond) bag times up to 10 us, the bag times are used.
    """
    times = np.asarray(track.times, dtype=float)[sel]
    stamps = np.asarray(getattr(track, 'stamps', times), dtype=float)
    stamps = stamps[sel] if stamps.shape == np.asarray(track.times).shape else times
    if (stamps.size == times.size and np.all(np.isfinite(stamps))
            and np.all(np.diff(stamps) > 0.0) and np.any(stamps != 0.0)):
        rel = (stamps - stamps[0]) - (times - times[0])
        if np.max(np.abs(rel)) > 1e-5:
            return stamps
    return times


def track_window(track, start=0.0, end=0.0, side='r', up=(0.0, 0.0, 1.0),
                 max_missing=MAX_MISSING):
    """
    Take the frames of a window of a track and put the arm into the body frame.

    Parameters
    ----------
    track : SkeletonTrack
        Track read by :func:`ocr_nodes.core.files.bags.read_skeleton_bag`.
    start, end : float
        Window in seconds from the bag start; both 0 = the whole track, end 0 = to the end.
    side : {'r', 'l'}
        Arm.
    up : array_like
        Vertical of the tracker frame.
    max_missing : float
        Largest share of frames allowed to miss an arm joint (those frames are left out).

    Returns
    -------
    TrackWindow

    Raises
    ------
    FitError
        A window outside the bag or empty, too few frames with the arm, non-finite samples.

    """
    start = float(start or 0.0)
    end = float(end or 0.0)
    times = np.asarray(track.times, dtype=float)
    if times.size == 0:
        raise FitError('the track has no frames')
    first, last = float(times[0]), float(times[-1])
    step = float(np.median(np.diff(times))) if times.size > 1 else 0.0
    if not (math.isfinite(start) and math.isfinite(end)) or (end and end <= start):
        raise FitError(f'bad window [{start}, {end}] s')
    if start < 0.0 or start > last or (end and end > last + step + 1e-9):
        raise FitError(f'window [{start:g}, {end or last:g}] s lies outside the bag, which '
                       f'covers {first:.3f}-{last:.3f} s')
    sel = (times >= start) & ((times <= end) if end else True)
    idx = np.flatnonzero(sel)
    if idx.size == 0:
        raise FitError(f'window [{start:g}, {end or last:g}] s holds no frame')
    if np.any(np.isinf(np.asarray(track.positions, dtype=float)[idx])):
        raise FitError('infinite joint positions in the window')
    joints = {k: v[idx] for k, v in track_joints(track).items()}
    try:
        frame = body_frame(joints, side=side, up=up)
        points, _ = arm_points(joints, side=side, up=up, frame=frame)
        per_frame = body_frame(joints, side=side, up=up, per_frame=True)
    except (ValueError, KeyError) as exc:
        raise FitError(f'cannot compute the body frame: {exc}') from None
    points['hand'] = np.where(np.all(np.isfinite(points['hand']), axis=1)[:, None],
                              points['hand'], points['wrist'])
    arm = np.stack([points['shoulder'], points['elbow'], points['hand']], axis=1)
    good = np.all(np.isfinite(arm), axis=(1, 2))
    n_bad = int(np.count_nonzero(~good))
    if n_bad > max_missing * idx.size:
        raise FitError(f'{n_bad} of {idx.size} frames miss the {side}_shoulder, '
                       f'{side}_elbow or {side}_hand/{side}_wrist (NaN); at most '
                       f'{max_missing:.0%} may')
    if np.count_nonzero(good) < MIN_FRAMES:
        raise FitError(f'too few frames: {int(np.count_nonzero(good))} with the arm in the '
                       f'window, need at least {MIN_FRAMES}')
    t = _time_axis(track, idx)[good]
    if not np.all(np.diff(t) > 0.0):
        raise FitError('frame times are not strictly increasing')
    lateral = per_frame.rotation[good][:, 1, :]          # body y axis in the tracker frame
    heading = np.unwrap(np.arctan2(lateral[:, 1], lateral[:, 0]))
    bag_s = times[idx][good]
    duration = (end - max(start, first)) if end else float(bag_s[-1] - bag_s[0])
    return TrackWindow(bag_s=bag_s, t=t, points={k: v[good] for k, v in points.items()},
                       heading=heading, frame_source=frame.source, dropped=n_bad,
                       duration_s=float(duration))


def window_movements(window, action, config=None):
    """
    Find the movements of the hand in a window (``tracking.segmentation``).

    Parameters
    ----------
    window : TrackWindow
        The frames.
    action : {'reach', 'punch'}
        A punch ends at full extension.
    config : SegmentationConfig, optional
        Thresholds.

    Returns
    -------
    list of Movement
        Frame indices into the window; ``start_s`` and ``end_s`` in bag time (s from the
        bag start, as the window and the fitted segment), the speeds from the measurement
        times.

    """
    found = find_movements(window.t, window.points['hand'], action=action,
                           config=config or SegmentationConfig())
    return [replace(m, start_s=float(window.bag_s[m.start_index]),
                    end_s=float(window.bag_s[m.end_index])) for m in found]


def parse_movement(text):
    """
    Return the movement choice written as text ('', 'auto', 'window', '0', '1', ...).

    Parameters
    ----------
    text : str or int or None
        As a user writes it (``--movement``, a service request, a manifest cell); '' or
        None is 'auto'.

    Returns
    -------
    str or int
        'auto', 'window' or a movement index (>= 0), as :func:`pick_movement` takes it.

    Raises
    ------
    ValueError
        Anything else.

    """
    if text is None or isinstance(text, (int, np.integer)) and not isinstance(text, bool):
        choice = 'auto' if text is None else int(text)
    else:
        word = str(text).strip().lower()
        choice = word or 'auto'
        if word.lstrip('-').isdigit():
            choice = int(word)
    if choice in MOVEMENT_CHOICES or isinstance(choice, int) and choice >= 0:
        return choice
    raise ValueError(f'movement must be "auto", "window" or an index >= 0, got {text!r}')


def pick_movement(movements, window, target, movement='auto'):
    """
    Choose the movement to fit.

    Parameters
    ----------
    movements : list of Movement
        Found in the window.
    window : TrackWindow
        The frames.
    target : numpy.ndarray
        (3,) target in the body frame, m.
    movement : {'auto', 'window'} or int
        'auto': the outward movement (any movement when there is none) that ends nearest
        the target; an int: that movement (0-based, in time order); 'window': the whole
        window.

    Returns
    -------
    Movement or None
        None for 'window'.

    Raises
    ------
    FitError
        No movement in the window, or the index is out of range.

    """
    if movement == 'window':
        return None
    if not movements:
        raise FitError('no movement found in the window: the hand never moves faster than '
                       'the segmentation thresholds (fit the window as one movement with '
                       'movement="window")')
    if movement == 'auto':
        outward = [m for m in movements if m.kind == 'outward'] or movements
        hand = window.points['hand']
        return min(outward, key=lambda m: float(np.linalg.norm(hand[m.end_index] - target)))
    try:
        index = int(movement)
    except (TypeError, ValueError):
        raise FitError(f'movement must be "auto", "window" or an index, got {movement!r}')
    if not 0 <= index < len(movements):
        raise FitError(f'movement {index} asked for, {len(movements)} found in the window')
    return movements[index]


def _rotate_z(points, angle):
    """Rotate (..., 3) points by ``angle`` about the vertical."""
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, dtype=float)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1],
                     p[..., 2]], axis=-1)


def fitted_frames(window, mv, action):
    """
    First and last frame of the fit of a movement: from the rest it leaves to its next rest.

    The 5 % thresholds mark the onset and the end as the thesis does, but the hand already
    moves (slowly) a frame or two before and after them; the fit takes the frames from the
    rest before the onset to the rest after the end (``Movement.rest_before_index`` and
    ``rest_after_index``: where the speed flank, extrapolated, reaches zero), so that t_f is
    the whole movement's duration and the start and final postures are seen. A punch ends
    at full extension, where the hand still moves: its end is not extended.

    Parameters
    ----------
    window : TrackWindow
        The frames.
    mv : Movement or None
        The movement (None: the whole window).
    action : {'reach', 'punch'}
        The action.

    Returns
    -------
    tuple of int
        (first, last) frame indices into the window.

    """
    if mv is None:
        return 0, window.t.size - 1
    return mv.rest_before_index, mv.end_index if action == 'punch' else mv.rest_after_index


def fit_window_movement(window, mv, action, target, subject, method=DEFAULT_METHOD,
                        n_points=N_POINTS, smoothing='gcv', noise_std=None, ml_options=None,
                        movements=(), build_map=False):
    """
    Fit one movement of a window (or the whole window).

    Parameters
    ----------
    window : TrackWindow
        The frames.
    mv : Movement or None
        The movement (None: the whole window).
    action : {'reach', 'punch'}
        Reach (3D arm, eq. (3.11)) or punch (planar arm in the plane of the punch,
        eq. (3.12)).
    target : numpy.ndarray
        (3,) target in the body frame, m.
    subject : TrackedSubject
        The subject model.
    method, n_points, smoothing, noise_std, ml_options
        As for :func:`ocr_nodes.core.ioc.fit.fit_angles`.
    movements : sequence of Movement
        All movements of the window (the fit records the index of ``mv`` among them).
    build_map : bool
        Build a cluster map for the fit's problem when none applies (see ``fit_angles``).

    Returns
    -------
    FitResult
        With ``segment``, ``subject`` and ``warnings`` filled.

    """
    i0, i1 = fitted_frames(window, mv, action)
    sel = slice(i0, i1 + 1)
    t = window.t[sel] - window.t[i0]
    # a movement lasts from its first fitted frame to its last; a window cut by hand as long
    # as it was asked for (its end may fall between frames)
    tf = float(t[-1]) if mv is not None else max(float(t[-1]), window.duration_s)
    if t.size < MIN_FRAMES:
        raise FitError(f'too few frames: the movement has {t.size}, need {MIN_FRAMES}')
    pts = {k: v[sel] for k, v in window.points.items()}
    warnings = list(subject.warnings())
    target = np.asarray(target, dtype=float)
    arm = models(action, subject.height_m, subject.mass_kg, n_points)[0]
    reach = float(arm.params.L1 + arm.params.L2)
    if not np.linalg.norm(target) <= REACH_MARGIN * reach:
        raise FitError(f'target {np.linalg.norm(target):.2f} m from the shoulder is beyond the '
                       f'reach of the arm model ({reach:.2f} m)')
    turn = math.degrees(float(np.ptp(window.heading[sel])))
    if turn > TORSO_TURN_WARNING_DEG:
        warnings.append(f'the shoulder line turns {turn:.0f} degrees during the movement; the '
                        f'arm model assumes a still torso')
    plane_deg = None
    fit_target = target
    if action == 'punch':
        # the plane of the punch: vertical, through the shoulder and the hand at its end
        end = pts['hand'][-1]
        yaw = math.atan2(end[1], end[0])
        plane_deg = math.degrees(yaw)
        pts = {k: _rotate_z(v, -yaw) for k, v in pts.items()}
        fit_target = _rotate_z(target, -yaw)
        if abs(fit_target[1]) > PLANE_OFFSET_WARNING_M:
            warnings.append(f'the target is {abs(fit_target[1]) * 100:.0f} cm beside the plane '
                            f'of the punch; it is fitted at its projection')
        fit_target = np.array([fit_target[0], fit_target[2]])
    q = arm_angles(pts, action)
    if not np.all(np.isfinite(q)):
        raise FitError('inverse kinematics failed (coincident joints?)')
    result = fit_angles(t, q, tf, action, fit_target, height=subject.height_m,
                        mass=subject.mass_kg, method=method, n_points=n_points,
                        smoothing=smoothing, noise_std=noise_std, points=pts,
                        ml_options=ml_options, build_map=build_map)
    model_tf = (result.extra.get('ml') or {}).get('model_tf')
    if model_tf and not 1.0 / TEMPO_WARNING_RATIO <= tf / model_tf <= TEMPO_WARNING_RATIO:
        warnings.append(f'the movement takes {tf:.2f} s, the model from its start '
                        f'{model_tf:.2f} s at these weights ({tf / model_tf:.1f}x); the '
                        f'weights barely change that duration, so the timing is not explained')
    movements = list(movements)
    end_s = float(window.bag_s[i1]) if mv is not None else float(window.bag_s[i0]) + tf
    segment = {'start_s': float(window.bag_s[i0]), 'end_s': end_s,
               'tf': tf, 'frames': int(t.size),
               'movement': movements.index(mv) if mv in movements else None,
               'kind': 'window' if mv is None else mv.kind,
               'ended_by': 'window' if mv is None else mv.ended_by,
               'torso_turn_deg': turn, 'punch_plane_deg': plane_deg, 'model_tf': model_tf}
    message = result.message + ''.join(f'; warning: {w}' for w in warnings)
    extra = dict(result.extra, body_frame_source=window.frame_source,
                 dropped_frames=window.dropped)
    return replace(result, message=message, segment=segment, subject=subject.to_dict(),
                   warnings=tuple(warnings), extra=extra)


def _subject(window, height, mass):
    """Return the subject model of a window (height to the centimetre from the track)."""
    try:
        subject = subject_from_points(window.points, height, mass)
    except ValueError as exc:
        raise FitError(str(exc)) from None
    if subject.source == 'track':
        rounded = round(subject.height_m / HEIGHT_RESOLUTION_M) * HEIGHT_RESOLUTION_M
        subject = replace(subject, height_m=rounded)
    return subject


def fit_track(track, action, target, height=None, mass=None, start=0.0, end=0.0,
              movement='auto', method=DEFAULT_METHOD, side='r', up=(0.0, 0.0, 1.0),
              n_points=N_POINTS, smoothing='gcv', noise_std=None, max_missing=MAX_MISSING,
              ml_options=None, segmentation=None, build_map=False):
    """
    Estimate the cost weights of one movement in a skeleton track (thesis ch. 3).

    Parameters
    ----------
    track : SkeletonTrack
        From :func:`ocr_nodes.core.files.bags.read_skeleton_bag` (joints r_shoulder, r_elbow,
        r_hand or r_wrist; l_shoulder/neck/torso for the heading).
    action : {'reach', 'punch'}
        Reach (3D arm, eq. (3.11)) or punch (planar arm, eq. (3.12)).
    target : array_like
        Target hand position in the body frame (x forward, y left, z up, origin at the
        shoulder), m; 3 numbers ((x, z) is taken as (x, 0, z)).
    height, mass : float, optional
        Subject body height (m) and mass (kg); None/0 = the height from the tracked arm
        length and the default mass.
    start, end : float
        Window in seconds from the bag start (both 0 = whole track).
    movement : {'auto', 'window'} or int
        Which movement of the window (see :func:`pick_movement`).
    method : {'ml', 'cubic', 'kkt'}
        Estimator (:mod:`ocr_nodes.core.ioc`).
    side : {'r', 'l'}
        Arm.
    up : array_like
        Tracker vertical.
    n_points, smoothing, noise_std, ml_options
        As for :func:`ocr_nodes.core.ioc.fit.fit_angles`.
    max_missing : float
        Largest share of frames allowed to miss an arm joint.
    segmentation : SegmentationConfig, optional
        Thresholds of the movement segmentation.
    build_map : bool
        Build (and cache) a cluster map for the fit's subject, start and target when none
        applies (a coarse weight sweep: seconds the first time).

    Returns
    -------
    FitResult
        The estimate with its segment, the movements found, the subject and the flags;
        ``fit_ms`` covers everything after the solvers are built.

    Raises
    ------
    FitError
        Bad input: unknown action or method, a window outside the bag, no movement, too
        few frames, NaN/inf samples, a target out of reach.

    """
    return _fit(track, action, target, height, mass, start, end, movement, method, side,
                up, n_points, smoothing, noise_std, max_missing, ml_options, segmentation,
                build_map, all_movements=False)[0]


def fit_all_movements(track, action, target, height=None, mass=None, start=0.0, end=0.0,
                      method=DEFAULT_METHOD, side='r', up=(0.0, 0.0, 1.0), n_points=N_POINTS,
                      smoothing='gcv', noise_std=None, max_missing=MAX_MISSING,
                      ml_options=None, segmentation=None, build_map=False):
    """
    Estimate the cost weights of every movement in a window of a track.

    Parameters
    ----------
    track : SkeletonTrack
        The track.
    action : {'reach', 'punch'}
        The action.
    target : array_like
        Target in the body frame, m.
    height, mass : float, optional
        Subject (None: from the track and the default mass).
    start, end : float
        Window, s from the bag start.
    method : {'ml', 'cubic', 'kkt'}
        Estimator.
    side : {'r', 'l'}
        Arm.
    up : array_like
        Tracker vertical.
    n_points, smoothing, noise_std, max_missing, ml_options, segmentation, build_map
        As for :func:`fit_track`.

    Returns
    -------
    list of FitResult
        One per movement found, in time order (a movement that cannot be fitted is a
        failed result with the reason); empty when the window holds no movement.

    """
    return _fit(track, action, target, height, mass, start, end, 'auto', method, side, up,
                n_points, smoothing, noise_std, max_missing, ml_options, segmentation,
                build_map, all_movements=True)


def _fit(track, action, target, height, mass, start, end, movement, method, side, up,
         n_points, smoothing, noise_std, max_missing, ml_options, segmentation, build_map,
         all_movements):
    """Run :func:`fit_track` (one movement) or :func:`fit_all_movements`."""
    if action not in ACTIONS:
        raise FitError(f'unknown action {action!r}; expected one of {list(ACTIONS)}')
    target = np.asarray(target, dtype=float).ravel()
    if target.size == 2:
        target = np.array([target[0], 0.0, target[1]])
    if target.size != 3 or not np.all(np.isfinite(target)):
        raise FitError(f'target must be 3 finite numbers (body frame, m), got {target}')
    with single_thread():   # small dense algebra: BLAS threads cost more than they give
        window = track_window(track, start, end, side=side, up=up, max_missing=max_missing)
        subject = _subject(window, height, mass)
        models(action, subject.height_m, subject.mass_kg, n_points)   # build before timing
        found = window_movements(window, action, segmentation)
    listed = tuple(m.to_dict() for m in found)
    if all_movements:
        chosen = found
    else:
        chosen = [pick_movement(found, window, target, movement)]
    out = []
    for mv in chosen:
        t_start = time.perf_counter()
        try:
            result = fit_window_movement(window, mv, action, target, subject, method=method,
                                         n_points=n_points, smoothing=smoothing,
                                         noise_std=noise_std, ml_options=ml_options,
                                         movements=found, build_map=build_map)
        except FitError as exc:
            if not all_movements:
                raise
            # one movement that cannot be fitted does not lose the others
            result = failed_result(action, method, str(exc), subject=subject.to_dict(),
                                   segment={'start_s': float(window.bag_s[mv.start_index]),
                                            'end_s': float(window.bag_s[mv.end_index]),
                                            'movement': found.index(mv), 'kind': mv.kind})
        out.append(replace(result, movements=listed,
                           fit_ms=(time.perf_counter() - t_start) * 1e3))
    return out
