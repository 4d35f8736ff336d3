"""
Movement segmentation on the hand-speed profile (thesis sec. 3.3.2, Fig. 3.5).

The thesis marks the start and the end of each action on the hand speed, whose profile is
roughly bell-shaped for the reach and for the return. Here the hand is taken relative to
the shoulder in the body frame (so that sway of the trunk is not movement of the arm), its
path is smoothed and differentiated by the penalised spline of
:mod:`~ocr_nodes.core.tracking.smoothing` (the smoothing parameter chosen by generalised
cross-validation, so the same rule works on noise-free motion capture and on a noisy
tracker, at 7 to 120 frames a second), and on the smoothed speed v(t):

* a movement is a stretch where v exceeds ``peak_fraction`` of the largest speed in the
  window (and at least ``min_peak_speed_mps``): the hysteresis's high threshold;
* it starts at the first frame at or above ``onset_fraction`` (5 %) of its own peak speed
  (the low threshold) and ends at the last frame before v falls below that level again,
  or earlier at the turning point where the hand, still moving, has gone farthest from its
  start and then comes back by ``turn_back_m`` (a reach that flows into its return
  without stopping); a punch ends where the hand is farthest from the shoulder (full
  extension, where its speed is still 20-50 % of the peak);
* movements shorter than ``min_duration_s`` or displacing the hand by less than
  ``min_amplitude_m`` are dropped;
* a movement that ends farther from the rest position (the hand where the window's first
  movement starts) than it started is ``outward``, else a ``return``; for a punch, one that
  ends farther from the shoulder (a strike; else a retraction).
"""
from dataclasses import dataclass

import numpy as np
from ocr_nodes.core.tracking.smoothing import smooth

#: kinds of movement: away from the rest position (a reach or a punch) or back to it
KINDS = ('outward', 'return')


@dataclass(frozen=True)
class SegmentationConfig:
    """
    Thresholds of :func:`find_movements`.

    Attributes
    ----------
    onset_fraction : float
        Low threshold: a movement starts and ends where the speed crosses this fraction of
        its own peak speed (5 %, as in the thesis's figures and the mocap annotations).
    peak_fraction : float
        High threshold: a speed peak counts as a movement when it exceeds this fraction of
        the largest speed in the window.
    min_peak_speed_mps : float
        ... and this absolute hand speed (m/s); below it the hand is at rest.
    min_duration_s : float
        Shortest movement kept (s).
    min_amplitude_m : float
        Smallest displacement of the hand between start and end kept (m).
    turn_back_m : float
        A movement that flows into the next one without stopping ends at the turning
        point: the hand has come back by this distance from the farthest point of its path
        from the start (m).
    noise_factor : float
        The low threshold is at least this many times the speed of the quietest tenth of
        the frames (a resting hand seen through the tracker's noise).
    extension_tol_m : float
        A punch ends at the first frame within this distance of its farthest reach (m).
    rest_search_s : float
        The rest around a movement (``Movement.rest_before_index``, ``rest_after_index``)
        is looked for this far at most before the onset and after the end (s).

    """

    onset_fraction: float = 0.05
    peak_fraction: float = 0.25
    min_peak_speed_mps: float = 0.15
    min_duration_s: float = 0.1
    min_amplitude_m: float = 0.05
    turn_back_m: float = 0.03
    noise_factor: float = 2.5
    extension_tol_m: float = 0.005
    rest_search_s: float = 0.1

    def __post_init__(self):
        """Validate the thresholds."""
        if not 0.0 < self.onset_fraction < self.peak_fraction < 1.0:
            raise ValueError('need 0 < onset_fraction < peak_fraction < 1')
        for name in ('min_peak_speed_mps', 'min_duration_s', 'min_amplitude_m',
                     'turn_back_m', 'rest_search_s'):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f'{name} must be >= 0')


@dataclass(frozen=True)
class Movement:
    """
    One movement found on the hand-speed profile.

    Attributes
    ----------
    start_index, end_index : int
        Frames (indices into the times given) of the onset and of the end.
    peak_index : int
        Frame of the peak speed.
    start_s, end_s : float
        Their times (s).
    peak_speed_mps : float
        Peak hand speed (smoothed), m/s.
    end_speed_mps : float
        Hand speed at the end, m/s.
    amplitude_m : float
        Distance between the hand at the start and at the end, m.
    kind : str
        'outward' (ends farther from the rest position than it starts) or 'return'.
    ended_by : str
        'speed' (fell below the low threshold), 'turn' (turned back without stopping),
        'extension' (punch: farthest from the shoulder) or 'window' (the window ended).
    rest_before_index, rest_after_index : int
        The frames nearest the times where the speed flank at the onset and at the end,
        extrapolated linearly, reaches zero (within ``SegmentationConfig.rest_search_s``,
        never inside a neighbouring movement): where
        the hand leaves its rest and comes to rest again, the first and last frames a fit
        of the movement takes. The 5 % thresholds mark the movement as the thesis does but
        miss its slow first and last frames. A movement that turns back without stopping
        or a punch at full extension ends at its end.

    """

    start_index: int
    end_index: int
    peak_index: int
    start_s: float
    end_s: float
    peak_speed_mps: float
    end_speed_mps: float
    amplitude_m: float
    kind: str
    ended_by: str
    rest_before_index: int
    rest_after_index: int

    @property
    def duration_s(self):
        """Return the duration t_f = end - start (s)."""
        return self.end_s - self.start_s

    def to_dict(self):
        """Return the movement as a dict of plain numbers and strings."""
        return {'start_index': int(self.start_index), 'end_index': int(self.end_index),
                'peak_index': int(self.peak_index), 'start_s': float(self.start_s),
                'end_s': float(self.end_s), 'duration_s': float(self.duration_s),
                'peak_speed_mps': float(self.peak_speed_mps),
                'end_speed_mps': float(self.end_speed_mps),
                'amplitude_m': float(self.amplitude_m), 'kind': self.kind,
                'ended_by': self.ended_by, 'rest_before_index': int(self.rest_before_index),
                'rest_after_index': int(self.rest_after_index)}


def hand_speed(t, hand):
    """
    Smoothed hand path and speed at the frames (penalised spline, GCV).

    Parameters
    ----------
    t : array_like
        (T,) strictly increasing frame times, s.
    hand : array_like
        (T, 3) hand positions relative to the shoulder, m (finite).

    Returns
    -------
    tuple of numpy.ndarray
        Smoothed positions (T, 3) and speeds (T,), m and m/s.

    """
    t = np.asarray(t, dtype=float)
    hand = np.asarray(hand, dtype=float)
    # about two frames a knot interval: flexible enough for a 0.2 s movement at 7 Hz and
    # for the speed crossings at 120 Hz; GCV decides how much of it the noise may use
    fit = smooth(t, hand, lam='gcv', n_segments=max(1, hand.shape[0] // 2))
    return fit(t, 0), np.linalg.norm(fit(t, 1), axis=1)


def _peaks(v, high):
    """Frames of the highest speed of each run of frames above ``high``."""
    above = v >= high
    peaks, i, n = [], 0, v.size
    while i < n:
        if above[i]:
            j = i
            while j + 1 < n and above[j + 1]:
                j += 1
            peaks.append(i + int(np.argmax(v[i:j + 1])))
            i = j + 1
        else:
            i += 1
    return peaks


def _extent(v, p, pk, last_end, floor, action, config):
    """Start, end and end reason of the movement around the speed peak ``pk``."""
    low = max(config.onset_fraction * v[pk], floor)
    start = pk
    while start - 1 > last_end and v[start - 1] >= low:
        start -= 1
    end = pk
    while end + 1 < v.size and v[end + 1] >= low:
        end += 1
    ended_by = 'speed' if end + 1 < v.size else 'window'
    if action != 'punch':
        # the turning point: farthest from the start before coming back turn_back_m
        away = np.linalg.norm(p[pk:end + 1] - p[start], axis=1)
        back = np.flatnonzero(np.maximum.accumulate(away) - away > config.turn_back_m)
        if back.size:
            end, ended_by = pk + int(np.argmax(away[:back[0]])), 'turn'
    return start, end, ended_by


def find_movements(t, hand, action='reach', config=SegmentationConfig(), shoulder_distance=None):
    """
    Find the movements of the hand in a window of frames.

    Parameters
    ----------
    t : array_like
        (T,) strictly increasing frame times, s.
    hand : array_like
        (T, 3) hand relative to the shoulder in the body frame, m (rows with NaN are
        bridged by the smoothing spline fitted to the others).
    action : {'reach', 'punch'}
        A punch ends at full extension (the hand farthest from the shoulder).
    config : SegmentationConfig
        Thresholds.
    shoulder_distance : array_like, optional
        (T,) distance of the hand from the shoulder (default: the norm of ``hand``), for the
        full extension of a punch.

    Returns
    -------
    list of Movement
        In time order; empty when the hand never moves faster than the thresholds.

    """
    t = np.asarray(t, dtype=float)
    hand = np.asarray(hand, dtype=float)
    good = np.all(np.isfinite(hand), axis=1)
    if np.count_nonzero(good) < 6:
        return []
    path = np.full_like(hand, np.nan)
    speed = np.full(t.shape, np.nan)
    p_good, v_good = hand_speed(t[good], hand[good])
    path[good], speed[good] = p_good, v_good
    idx = np.flatnonzero(good)
    v = v_good
    p = p_good
    # the reach of a punch on the measured positions: a spline smooths the kink where the
    # arm stops straight; the tolerance grows with the tracker's noise (what the spline took)
    dist = (np.linalg.norm(hand[good], axis=1) if shoulder_distance is None
            else np.asarray(shoulder_distance, dtype=float)[good])
    ext_tol = config.extension_tol_m + 2.0 * float(
        np.sqrt(np.mean(np.sum((hand[good] - p) ** 2, axis=1))))
    # the largest speed away from the window's ends: the spline's end effects on a noisy
    # track can exceed any real speed there (and would hide every movement)
    inner = v[1:-1] if v.size > 4 else v
    high = max(config.peak_fraction * float(np.max(inner)), config.min_peak_speed_mps)
    # the speed of a resting hand through the tracker's noise: the quietest frames
    floor = config.noise_factor * float(np.percentile(v, 10))
    movements = []
    last_end = -1
    for pk in _peaks(v, high):
        if pk <= last_end or pk in (0, v.size - 1):
            continue   # a speed peak at the window's edge is the spline's end effect
        # the stretch above the low threshold of its own peak, up to a turning point; a
        # movement made of sub-movements has its peak in a later one, which raises the
        # threshold
        while True:
            start, end, ended_by = _extent(v, p, pk, last_end, floor, action, config)
            top = start + int(np.argmax(v[start:end + 1]))
            if top == pk:
                break
            pk = top
        if action == 'punch' and np.max(dist[pk:end + 1]) > dist[start]:
            # a strike (away from the shoulder) ends at full extension: the first frame
            # within extension_tol_m of the farthest reach (an arm held straight, or the
            # spline's overshoot of a sudden stop, must not move the end later)
            reach = dist[pk:end + 1]
            end = pk + int(np.flatnonzero(reach >= np.max(reach) - ext_tol)[0])
            ended_by = 'extension'
        last_end = end
        duration = t[idx[end]] - t[idx[start]]
        amplitude = float(np.linalg.norm(p[end] - p[start]))
        if duration < config.min_duration_s or amplitude < config.min_amplitude_m:
            continue
        movements.append((start, end, pk, amplitude, ended_by))
    if not movements:
        return []
    rest = p[movements[0][0]]
    out = []
    for k, (start, end, pk, amplitude, ended_by) in enumerate(movements):
        lo = movements[k - 1][1] + 1 if k else 0
        hi = movements[k + 1][0] - 1 if k + 1 < len(movements) else v.size - 1
        before = _rest_frame(t[idx], v, start, -1, lo, config.rest_search_s)
        after = (_rest_frame(t[idx], v, end, 1, hi, config.rest_search_s)
                 if ended_by == 'speed' else end)
        if action == 'punch':   # a strike goes away from the shoulder, a retraction back
            outward = dist[end] > dist[start]
        else:
            outward = np.linalg.norm(p[end] - rest) > np.linalg.norm(p[start] - rest)
        out.append(Movement(
            start_index=int(idx[start]), end_index=int(idx[end]), peak_index=int(idx[pk]),
            start_s=float(t[idx[start]]), end_s=float(t[idx[end]]),
            peak_speed_mps=float(v[pk]), end_speed_mps=float(v[end]), amplitude_m=amplitude,
            kind='outward' if outward else 'return', ended_by=ended_by,
            rest_before_index=int(idx[before]), rest_after_index=int(idx[after])))
    return out


def _rest_frame(t, v, k, step, bound, reach_s):
    """
    Return the frame where the hand rests, before (step -1) or after (+1) the crossing k.

    The speed flank at the crossing, extrapolated linearly to zero speed, gives the time
    the hand leaves (or reaches) its rest; the frame nearest it, not past ``bound`` (the
    neighbouring movement or the window's edge) nor more than ``reach_s`` from ``k``. The
    smoothed speed itself cannot tell: the spline spreads a sudden start over a frame or
    two, which at 30 Hz puts 3 % of the peak speed on the last frame of the rest.
    """
    inner = k - step
    if not 0 <= inner < v.size:
        return k
    slope = (v[inner] - v[k]) / (t[inner] - t[k])          # speed per second, inwards
    rest_t = t[k] - v[k] / slope if slope * step < 0 else t[k]
    rest_t = float(np.clip(rest_t, t[k] - reach_s, t[k] + reach_s))
    j = k
    while (j + step - bound) * step <= 0 and \
            abs(t[j + step] - rest_t) < abs(t[j] - rest_t):
        j += step
    return j
