"""
The synthetic body tracker: what a skeleton tracker reports of a simulated arm motion.

Body frame: origin at the right shoulder, x forward, y left, z up (the base frame of the 3D
arm of appendix A; the planar arm of appendix B moves in its sagittal x-z plane and is lifted
to it by :func:`ocr_nodes.core.model.arm2d.lift_to_3d`). The tracked joints
(``JOINT_NAMES``) are the right shoulder, elbow, wrist and hand from the arm's forward
kinematics, and the left shoulder, neck and torso centre, fixed relative to the shoulder:
the left shoulder a shoulder width along y, the neck and the torso centre half-way between
the shoulders, above and below the shoulder line (:func:`body_points`; by default sizes are
fractions of the body height).

World frame: the body frame rotated about the vertical and translated
(:func:`world_transform`, ``p_world = R p_body + t``).

Noise: independent Gaussian noise per joint and axis (:func:`gaussian_noise`; isotropic, so
the same in either frame). The demo tracker (:class:`TrackerConfig`, :func:`tracker_frames`)
adds it in the body frame and also loses hands and produces outliers; the tracks of
:func:`skeleton_track` (inverse optimal control on simulated data) add it to the world
positions. Each keeps the order in which it draws its noise, so seeded streams are
reproducible.

Used by ``ocr make-demo-bags`` (:func:`ocr_nodes.core.sim.demo_data.sample_stream`),
``ocr simulate --bag`` (the body frame at shoulder height, ``SHOULDER_HEIGHT_FRACTION``) and
``ocr report-ioc``, ``ocr bench ioc`` and the tests (:func:`skeleton_track`).
"""
from dataclasses import dataclass
import math

import numpy as np
from ocr_nodes.core.files.bags import SkeletonTrack
from ocr_nodes.core.model.arm2d import lift_to_3d

JOINT_NAMES = ('r_shoulder', 'r_elbow', 'r_wrist', 'r_hand', 'l_shoulder', 'neck', 'torso')
#: biacromial (shoulder) width as a fraction of body height
SHOULDER_WIDTH_FRACTION = 0.22
#: neck above, torso centre below the shoulder line, fractions of body height
NECK_HEIGHT_FRACTION = 0.05
TORSO_DEPTH_FRACTION = 0.19
#: joints of :func:`skeleton_track`'s tracks, in the order of their positions and noise draw
TRACK_JOINT_NAMES = ('r_shoulder', 'r_elbow', 'r_wrist', 'r_hand', 'l_shoulder', 'torso', 'neck')
#: shoulder height above the floor as a fraction of body height (Winter (1990))
SHOULDER_HEIGHT_FRACTION = 0.818


@dataclass(frozen=True)
class TrackerConfig:
    """
    The simulated tracker of the demo bags.

    Attributes
    ----------
    rate_hz : float
        Frame rate.
    noise_std_m : float
        Per-joint, per-axis Gaussian noise (m).
    hand_dropout_prob : float
        Probability that a frame loses the hand and wrist.
    outlier_prob : float
        Probability that a frame's hand is displaced by ``outlier_offset_m`` in a random
        direction.
    outlier_offset_m : float
        Size of an outlier displacement.
    world_yaw_rad : float
        Rotation of the body frame about the vertical in the world frame.
    world_offset_m : tuple of float
        Position of the right shoulder in the world frame.

    """

    rate_hz: float = 30.0
    noise_std_m: float = 0.015
    hand_dropout_prob: float = 0.01
    outlier_prob: float = 0.003
    outlier_offset_m: float = 0.4
    world_yaw_rad: float = 0.6
    world_offset_m: tuple = (1.6, -0.4, 1.45)


def body_points(arm, q, torso_m=None):
    """
    Tracked joints of an arm motion in the body frame.

    Parameters
    ----------
    arm : Arm3D or Arm2D
        The arm (planar arm: its x-z plane is the right shoulder's sagittal plane).
    q : array_like, shape (T, nq) or (T, 2 nq)
        Joint angles, or states whose first nq columns are the angles.
    torso_m : tuple of float, optional
        (shoulder width, neck height above the shoulder line, torso centre depth below it),
        m. Default: ``SHOULDER_WIDTH_FRACTION``, ``NECK_HEIGHT_FRACTION`` and
        ``TORSO_DEPTH_FRACTION`` of the arm's body height.

    Returns
    -------
    dict
        Joint name -> (T, 3), for the joints of ``JOINT_NAMES`` in that order.

    """
    q = np.asarray(q, dtype=float)[:, :arm.nq]
    n = q.shape[0]
    if torso_m is None:
        height = float(arm.params.height)
        width = SHOULDER_WIDTH_FRACTION * height
        neck, depth = NECK_HEIGHT_FRACTION * height, TORSO_DEPTH_FRACTION * height
    else:
        width, neck, depth = torso_m

    def fixed(p):
        return np.tile(np.asarray(p, dtype=float), (n, 1))

    return {'r_shoulder': np.zeros((n, 3)), 'r_elbow': lift_to_3d(arm.elbow(q)),
            'r_wrist': lift_to_3d(arm.wrist(q)), 'r_hand': lift_to_3d(arm.fk(q)),
            'l_shoulder': fixed([0.0, width, 0.0]),
            'neck': fixed([0.0, 0.5 * width, neck]),
            'torso': fixed([0.0, 0.5 * width, -depth])}


def world_transform(yaw_rad, offset_m):
    """
    Rotation and translation from the body frame to the world frame.

    Parameters
    ----------
    yaw_rad : float
        Rotation about the vertical.
    offset_m : array_like, shape (3,)
        World position of the body-frame origin.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        R (3, 3) and t (3,) with ``p_world = R p_body + t``.

    """
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot, np.asarray(offset_m, dtype=float)


def gaussian_noise(points, noise_std_m, rng):
    """
    Add independent Gaussian noise to every coordinate.

    Parameters
    ----------
    points : numpy.ndarray
        Positions (..., 3), m.
    noise_std_m : float
        Standard deviation per coordinate, m.
    rng : numpy.random.Generator
        Source of the noise (one draw of ``points.shape``).

    Returns
    -------
    numpy.ndarray
        The noisy positions.

    """
    return points + noise_std_m * rng.standard_normal(points.shape)


def tracker_frames(points, tracker, rng):
    """
    Pass body-frame joints through the demo tracker: noise, outliers, world frame, dropouts.

    Parameters
    ----------
    points : dict
        Joint name -> (T, 3) body-frame positions (:func:`body_points`).
    tracker : TrackerConfig
        Noise and world-frame settings.
    rng : numpy.random.Generator
        Source of the noise: the dropout and outlier frames, then per joint of
        ``JOINT_NAMES`` its noise (and after the hand's, the outlier directions).

    Returns
    -------
    (dict, numpy.ndarray, numpy.ndarray)
        World-frame joints (NaN rows where a joint is lost), and boolean masks (T,) of the
        frames with a dropped hand and with an outlier hand.

    """
    rot, offset = world_transform(tracker.world_yaw_rad, tracker.world_offset_m)
    n = next(iter(points.values())).shape[0]
    dropped = rng.random(n) < float(tracker.hand_dropout_prob)
    outlier = (rng.random(n) < float(tracker.outlier_prob)) & ~dropped
    out = {}
    for name in JOINT_NAMES:
        body = np.asarray(points[name], dtype=float)
        noisy = gaussian_noise(body, float(tracker.noise_std_m), rng)
        if name == 'r_hand' and np.any(outlier):
            direction = rng.standard_normal((int(outlier.sum()), 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            noisy[outlier] += float(tracker.outlier_offset_m) * direction
        world = noisy @ rot.T + offset
        if name in ('r_hand', 'r_wrist'):
            world[dropped] = np.nan
        out[name] = world
    return out, dropped, outlier


def skeleton_track(arm, fit, rate, noise=0.0, rng=None, yaw=0.9, shift=(1.2, -0.4, 1.1),
                   hold=0.3, torso_m=(0.36, 0.08, 0.3), rest_s=0.0):
    """
    Tracker-like skeleton stream of a cubic motion (the data of ``ocr report-ioc``).

    Parameters
    ----------
    arm : Arm3D or Arm2D
        The arm.
    fit : CubicFit
        The motion (``fit.tf`` long).
    rate : float
        Frame rate, Hz; the final instant is sampled too.
    noise : float
        Gaussian noise per world coordinate, m (0: none, and ``rng`` is not used).
    rng : numpy.random.Generator, optional
        Source of the noise (one draw of shape (T, joints, 3)).
    yaw : float
        Rotation of the body frame about the vertical, rad.
    shift : tuple of float
        World position of the right shoulder, m.
    hold : float
        Time of the first frame, s (the motion starts ``hold`` s into the track).
    torso_m : tuple of float
        Shoulder width, neck height and torso depth of :func:`body_points`, m (the same for
        every subject).
    rest_s : float
        Still frames before and after the motion, s (the arm at its start and end posture:
        a whole recording rather than the cut movement; the motion then starts
        ``hold + rest_s`` s into the track).

    Returns
    -------
    tuple
        (SkeletonTrack, hold); the joints are ``TRACK_JOINT_NAMES``.

    """
    tf = fit.tf
    t = np.arange(0.0, tf + 1e-9, 1.0 / rate)
    if t[-1] < tf - 1e-9:
        t = np.r_[t, tf]
    q = fit.evaluate(t)[0]
    first = hold
    if rest_s > 0.0:
        n_rest = int(round(rest_s * rate))
        q = np.concatenate([np.repeat(q[:1], n_rest, axis=0), q,
                            np.repeat(q[-1:], n_rest, axis=0)])
        t = n_rest / rate + np.r_[np.arange(-n_rest, 0) / rate, t,
                                  t[-1] + np.arange(1, n_rest + 1) / rate]
        hold = first + n_rest / rate
    points = body_points(arm, q, torso_m=torso_m)
    rot, offset = world_transform(yaw, shift)
    world = np.stack([points[name] for name in TRACK_JOINT_NAMES], axis=1) @ rot.T + offset
    if noise:
        world = gaussian_noise(world, noise, rng)
    track = SkeletonTrack(times=t + first, stamps=t + first, joint_names=TRACK_JOINT_NAMES,
                          positions=world, confidences=np.full(world.shape[:2], np.nan),
                          body_id='0', frame_id='world', topic='/skeleton')
    return track, hold
