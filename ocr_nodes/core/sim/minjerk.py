"""
Minimum-jerk reaching streams: test data that the recognizer's own model did not make.

The recognizer's modes are optimal-control problems (thesis ch. 4); streams simulated with
the same problems (:mod:`ocr_nodes.core.sim.demo_data`) cannot show whether it recognises
people. This generator uses none of the project's optimal control: the hand follows the
minimum-jerk path of Flash & Hogan (1985) between rest and targets,

    x(t) = x0 + (x1 - x0) s(tau),  s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5,  tau = t / T,

whose velocity and acceleration vanish at both ends and whose peak speed is 1.875 |x1 - x0|
/ T at tau = 1/2. The arm's joints come from the hand: the elbow on the circle of positions
that the segment lengths L1, L2 allow (its swivel angle chosen so that the elbow hangs
below and beside the shoulder-hand line), then the closed-form inverse kinematics of
:func:`ocr_nodes.core.tracking.ik.ik_arm3d`; the tracked joints and the tracker (noise,
dropouts, world frame) are those of :mod:`ocr_nodes.core.sim.tracker`.

A stream (:func:`draw_scenario`, then :func:`scenario_track` at any rate) is a subject of
a random height (segment lengths by Winter's fractions,
:mod:`ocr_nodes.core.model.anthropometrics`), a rest posture, and a sequence of reaches to
the library's targets, each from rest or on from the previous target, with durations,
holds and endpoints that miss the target by a few centimetres as real reaches do (sec.
3.3.2 measures 1.7-6.5 cm); after a hold the hand returns to rest or goes on. Per frame the
ground truth: the mode of the reach from its outward onset to the end of its hold,
``REST_LABEL`` on rest and return frames, and the phase (``PHASE_*``).
"""
from dataclasses import dataclass, replace
import math

import numpy as np
from ocr_nodes.core.files.bags import SkeletonTrack
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.sim.tracker import (body_points, JOINT_NAMES, SHOULDER_HEIGHT_FRACTION,
                                        tracker_frames, TrackerConfig)
from ocr_nodes.core.tracking.ik import ik_arm3d

#: truth label of rest and return frames (library modes are 0 .. K-1)
REST_LABEL = -1
#: phases of a frame: at rest, outward reach, hold at the endpoint, return to rest
PHASE_REST, PHASE_OUTWARD, PHASE_HOLD, PHASE_RETURN = 0, 1, 2, 3


@dataclass(frozen=True)
class MinJerkConfig:
    """
    Ranges the streams are drawn from (uniform unless stated).

    Attributes
    ----------
    height_range_m : tuple of float
        Body height of the subject.
    bmi_range : tuple of float
        Body-mass index (mass = BMI H^2), for the arm's parameters.
    reaches : tuple of int
        Number of reaches in a stream (inclusive range).
    duration_range_s : tuple of float
        Duration T of a movement (outward, on to the next target, or return).
    hold_range_s : tuple of float
        Time at the endpoint.
    rest_range_s : tuple of float
        Time at rest at the start, the end and between a return and the next reach.
    p_return : float
        Probability that the hand returns to rest after a hold (else it goes on).
    miss_range_m : tuple of float
        Distance of the endpoint from the target, in a random direction.
    noise_range_m : tuple of float
        Tracker noise per joint and axis, per stream.
    dropout_range : tuple of float
        Probability that a frame loses the hand and wrist, per stream.
    burst_rate_hz : float
        Mean rate of longer dropouts (the hand lost for ``burst_range_s``).
    burst_range_s : tuple of float
        Duration of a longer dropout.
    rest_flexion_range_rad : tuple of float
        Elbow angle of the rest posture (arm hanging, forearm slightly forward).
    swivel_out_range : tuple of float
        How far out to the side (per unit down) the elbow points.
    reach_fraction : float
        Endpoints are kept within this fraction of the arm's length L1 + L2.

    """

    height_range_m: tuple = (1.55, 1.95)
    bmi_range: tuple = (19.0, 28.0)
    reaches: tuple = (5, 8)
    duration_range_s: tuple = (0.5, 1.5)
    hold_range_s: tuple = (0.2, 1.5)
    rest_range_s: tuple = (0.5, 1.5)
    p_return: float = 0.5
    miss_range_m: tuple = (0.01, 0.08)
    noise_range_m: tuple = (0.005, 0.03)
    dropout_range: tuple = (0.0, 0.03)
    burst_rate_hz: float = 0.05
    burst_range_s: tuple = (0.1, 0.4)
    rest_flexion_range_rad: tuple = (0.15, 0.45)
    swivel_out_range: tuple = (0.2, 0.6)
    reach_fraction: float = 0.95


@dataclass(frozen=True)
class Segment:
    """
    One piece of the hand path: a minimum-jerk movement or a still interval.

    Attributes
    ----------
    start_s, duration_s : float
        Start time and length.
    start_m, end_m : tuple of float
        Hand at the start and the end (shoulder frame); equal for a still interval.
    phase : int
        ``PHASE_*`` of its frames.
    label : int
        Mode index of its frames, or ``REST_LABEL``.

    """

    start_s: float
    duration_s: float
    start_m: tuple
    end_m: tuple
    phase: int
    label: int


@dataclass(frozen=True)
class Scenario:
    """
    A drawn stream, independent of the frame rate.

    Attributes
    ----------
    height_m, mass_kg : float
        The subject.
    rest_m : tuple of float
        Hand at rest (shoulder frame).
    swivel_out : float
        Elbow direction parameter of :func:`elbow_positions`.
    segments : tuple of Segment
        The hand path in time order, from t = 0.
    noise_std_m, dropout_prob : float
        The tracker of this stream.
    bursts : tuple of (float, float)
        Start and length (s) of longer dropouts.
    world_yaw_rad : float
        Heading of the body in the tracker's frame.
    seed : int
        Seed of the tracker noise.

    """

    height_m: float
    mass_kg: float
    rest_m: tuple
    swivel_out: float
    segments: tuple
    noise_std_m: float
    dropout_prob: float
    bursts: tuple
    world_yaw_rad: float
    seed: int

    @property
    def duration_s(self):
        """Length of the stream (s)."""
        last = self.segments[-1]
        return last.start_s + last.duration_s

    def arm(self):
        """Build the subject's 3D arm model (appendix A)."""
        return Arm3D(arm_params(self.height_m, self.mass_kg))


def min_jerk_fraction(tau):
    """
    Share s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 of the way a minimum-jerk path has covered.

    Parameters
    ----------
    tau : array_like
        Normalised time t / T in [0, 1].

    Returns
    -------
    numpy.ndarray
        s(tau), the same shape.

    """
    tau = np.asarray(tau, dtype=float)
    return tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau ** 2)


def min_jerk(x0, x1, duration_s, t):
    """
    Minimum-jerk path from rest at x0 to rest at x1 (Flash & Hogan 1985).

    Parameters
    ----------
    x0, x1 : array_like, shape (3,)
        Start and end points.
    duration_s : float
        Movement time T (> 0).
    t : array_like, shape (N,)
        Times from the movement's start; clipped to [0, T].

    Returns
    -------
    (numpy.ndarray, numpy.ndarray, numpy.ndarray)
        Position, velocity and acceleration, each (N, 3).

    """
    x0, x1 = np.asarray(x0, dtype=float), np.asarray(x1, dtype=float)
    duration_s = float(duration_s)
    tau = np.clip(np.asarray(t, dtype=float) / duration_s, 0.0, 1.0)[:, None]
    d = (x1 - x0)[None, :]
    s = min_jerk_fraction(tau)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 / duration_s
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / duration_s ** 2
    return x0 + d * s, d * ds, d * dds


def elbow_positions(hand, upper_m, lower_m, swivel_out=0.4):
    """
    Elbow for each hand position of a two-link arm with the shoulder at the origin.

    The elbow lies on the circle of points at ``upper_m`` from the shoulder and ``lower_m``
    from the hand; of these the one farthest along ``(0, -swivel_out, -1)`` (below and, for a
    right arm, outside the shoulder-hand line) is taken.

    Parameters
    ----------
    hand : array_like, shape (N, 3)
        Hand positions (shoulder frame, x forward, y left, z up); their distance from the
        shoulder must not exceed ``upper_m + lower_m``.
    upper_m, lower_m : float
        Segment lengths L1 and L2.
    swivel_out : float
        Sideways component of the elbow's preferred direction.

    Returns
    -------
    numpy.ndarray, shape (N, 3)

    """
    hand = np.atleast_2d(np.asarray(hand, dtype=float))
    dist = np.linalg.norm(hand, axis=1)
    if np.any(dist > upper_m + lower_m + 1e-9) or np.any(dist < abs(upper_m - lower_m)):
        raise ValueError("hand positions out of the arm's reach")
    axis = hand / dist[:, None]
    along = (upper_m ** 2 - lower_m ** 2 + dist ** 2) / (2.0 * dist)
    radius = np.sqrt(np.maximum(upper_m ** 2 - along ** 2, 0.0))
    pref = np.array([0.0, -float(swivel_out), -1.0])
    perp = pref[None, :] - (axis @ pref)[:, None] * axis
    norm = np.linalg.norm(perp, axis=1)
    small = norm < 1e-6
    if np.any(small):                     # hand along the preferred direction: elbow forward
        alt = np.array([1.0, 0.0, 0.0])
        perp[small] = alt - (axis[small] @ alt)[:, None] * axis[small]
        norm[small] = np.linalg.norm(perp[small], axis=1)
    return along[:, None] * axis + radius[:, None] * perp / norm[:, None]


def _uniform(rng, bounds):
    return float(rng.uniform(bounds[0], bounds[1]))


def _endpoint(target, rng, config, reach_m):
    """Target missed by a random distance in a random direction, within reach."""
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    point = np.asarray(target, dtype=float) + _uniform(rng, config.miss_range_m) * direction
    dist = np.linalg.norm(point)
    if dist > config.reach_fraction * reach_m:
        point *= config.reach_fraction * reach_m / dist
    return point


def draw_scenario(targets, rng, config=None):
    """
    Draw a stream: subject, rest posture, reaches, tracker.

    Parameters
    ----------
    targets : array_like, shape (K, 3)
        The library's targets (shoulder frame), in mode order.
    rng : numpy.random.Generator
        Source of every choice.
    config : MinJerkConfig, optional
        Ranges (default ``MinJerkConfig()``).

    Returns
    -------
    Scenario

    Raises
    ------
    ValueError
        Fewer than two targets (a reach goes on to a different target).

    """
    config = MinJerkConfig() if config is None else config
    targets = np.asarray(targets, dtype=float)
    if targets.ndim != 2 or targets.shape[0] < 2 or targets.shape[1] != 3:
        raise ValueError('draw_scenario needs two or more targets (K, 3)')
    height = _uniform(rng, config.height_range_m)
    mass = _uniform(rng, config.bmi_range) * height ** 2
    params = arm_params(height, mass)
    arm = Arm3D(params)
    rest = arm.fk(np.array([0.0, 0.0, 0.5 * math.pi,
                            _uniform(rng, config.rest_flexion_range_rad)]))
    segments = []
    clock = [0.0]

    def add(duration, start, end, phase, label):
        segments.append(Segment(clock[0], float(duration), tuple(map(float, start)),
                                tuple(map(float, end)), phase, int(label)))
        clock[0] += float(duration)

    add(_uniform(rng, config.rest_range_s), rest, rest, PHASE_REST, REST_LABEL)
    here, previous = rest, None
    n_reaches = int(rng.integers(config.reaches[0], config.reaches[1] + 1))
    reach_m = params.L1 + params.L2
    for k in range(n_reaches):
        choices = [m for m in range(targets.shape[0]) if m != previous]
        mode = int(choices[int(rng.integers(len(choices)))])
        end = _endpoint(targets[mode], rng, config, reach_m)
        add(_uniform(rng, config.duration_range_s), here, end, PHASE_OUTWARD, mode)
        add(_uniform(rng, config.hold_range_s), end, end, PHASE_HOLD, mode)
        here, previous = end, mode
        if k == n_reaches - 1 or rng.random() < config.p_return:
            add(_uniform(rng, config.duration_range_s), here, rest, PHASE_RETURN, REST_LABEL)
            add(_uniform(rng, config.rest_range_s), rest, rest, PHASE_REST, REST_LABEL)
            here = rest
    total = clock[0]
    bursts = []
    for _ in range(int(rng.poisson(config.burst_rate_hz * total))):
        bursts.append((_uniform(rng, (0.0, total)), _uniform(rng, config.burst_range_s)))
    return Scenario(height_m=height, mass_kg=mass, rest_m=tuple(map(float, rest)),
                    swivel_out=_uniform(rng, config.swivel_out_range),
                    segments=tuple(segments),
                    noise_std_m=_uniform(rng, config.noise_range_m),
                    dropout_prob=_uniform(rng, config.dropout_range),
                    bursts=tuple(bursts), world_yaw_rad=_uniform(rng, (-math.pi, math.pi)),
                    seed=int(rng.integers(2 ** 31)))


def hand_path(scenario, times):
    """
    Hand position, truth label and phase of a scenario at the given times.

    Parameters
    ----------
    scenario : Scenario
        The stream.
    times : array_like, shape (N,)
        Times (s) in [0, duration].

    Returns
    -------
    (numpy.ndarray, numpy.ndarray, numpy.ndarray)
        Hand (N, 3) in the shoulder frame, label (N,) and phase (N,) ints.

    """
    times = np.asarray(times, dtype=float)
    hand = np.empty((times.size, 3))
    label = np.empty(times.size, dtype=int)
    phase = np.empty(times.size, dtype=int)
    starts = np.array([s.start_s for s in scenario.segments])
    index = np.clip(np.searchsorted(starts, times, side='right') - 1, 0, starts.size - 1)
    for n, seg in enumerate(scenario.segments):
        sel = index == n
        if not np.any(sel):
            continue
        hand[sel] = min_jerk(seg.start_m, seg.end_m, seg.duration_s,
                             times[sel] - seg.start_s)[0]
        label[sel] = seg.label
        phase[sel] = seg.phase
    return hand, label, phase


def arm_angles(scenario, hand, arm=None):
    """
    Joint angles of the scenario's arm that put its hand at ``hand`` (elbow by swivel rule).

    Parameters
    ----------
    scenario : Scenario
        The stream (subject, swivel).
    hand : array_like, shape (N, 3)
        Hand positions (shoulder frame), in time order.
    arm : Arm3D, optional
        The subject's arm (built from the scenario when None).

    Returns
    -------
    numpy.ndarray, shape (N, 4)
        q = (thz, thy, thx, the), continuous in time.

    """
    arm = scenario.arm() if arm is None else arm
    hand = np.atleast_2d(np.asarray(hand, dtype=float))
    elbow = elbow_positions(hand, arm.params.L1, arm.params.L2, scenario.swivel_out)
    return ik_arm3d(np.zeros_like(hand), elbow, hand)


@dataclass(frozen=True)
class GeneratedStream:
    """
    A scenario sampled at one rate.

    Attributes
    ----------
    track : SkeletonTrack
        What the tracker reports (world frame, ``JOINT_NAMES``).
    truth : numpy.ndarray of int, shape (T,)
        Mode index per frame, ``REST_LABEL`` at rest and on the return.
    phase : numpy.ndarray of int, shape (T,)
        ``PHASE_*`` per frame.
    hand_m : numpy.ndarray, shape (T, 3)
        True hand (shoulder frame).
    q : numpy.ndarray, shape (T, 4)
        True joint angles.
    rate_hz : float
        Frame rate.

    """

    track: SkeletonTrack
    truth: np.ndarray
    phase: np.ndarray
    hand_m: np.ndarray
    q: np.ndarray
    rate_hz: float


def scenario_track(scenario, rate_hz, noise=True):
    """
    Sample a scenario at a frame rate through the simulated tracker.

    The tracker's randomness comes from ``scenario.seed`` (so the same scenario at the
    same rate always gives the same track).

    Parameters
    ----------
    scenario : Scenario
        The stream.
    rate_hz : float
        Frame rate.
    noise : bool
        Add the scenario's noise and dropouts (False: the exact joints).

    Returns
    -------
    GeneratedStream

    """
    rate_hz = float(rate_hz)
    times = np.arange(0.0, scenario.duration_s, 1.0 / rate_hz)
    hand, label, phase = hand_path(scenario, times)
    arm = scenario.arm()
    q = arm_angles(scenario, hand, arm)
    points = body_points(arm, q)
    rng = np.random.default_rng([scenario.seed, int(round(rate_hz * 1000))])
    tracker = TrackerConfig(
        rate_hz=rate_hz, noise_std_m=scenario.noise_std_m if noise else 0.0,
        hand_dropout_prob=scenario.dropout_prob if noise else 0.0, outlier_prob=0.0,
        world_yaw_rad=scenario.world_yaw_rad,
        world_offset_m=(0.0, 0.0, SHOULDER_HEIGHT_FRACTION * scenario.height_m))
    world, _, _ = tracker_frames(points, tracker, rng)
    if noise:
        for start, length in scenario.bursts:
            lost = (times >= start) & (times < start + length)
            for name in ('r_hand', 'r_wrist'):
                world[name][lost] = np.nan
    positions = np.stack([world[name] for name in JOINT_NAMES], axis=1)
    track = SkeletonTrack(times=times, stamps=times, joint_names=JOINT_NAMES,
                          positions=positions,
                          confidences=np.full(positions.shape[:2], np.nan), body_id='0',
                          frame_id='world', topic='/skeleton')
    return GeneratedStream(track=track, truth=label, phase=phase, hand_m=hand, q=q,
                           rate_hz=rate_hz)


def shortened(scenario, reaches):
    """
    Return the scenario cut after its first ``reaches`` reaches (quick tests).

    Parameters
    ----------
    scenario : Scenario
        The stream.
    reaches : int
        Outward reaches to keep (the hold and a following return and rest too).

    Returns
    -------
    Scenario

    """
    kept, count = [], 0
    for seg in scenario.segments:
        if seg.phase == PHASE_OUTWARD:
            count += 1
            if count > reaches:
                break
        kept.append(seg)
    return replace(scenario, segments=tuple(kept))
