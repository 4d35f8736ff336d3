"""
Online ingest of validated skeleton frames: body frame, arm angles, shoulder-relative hand.

The offline path (:mod:`ocr_nodes.core.ioc.fit`) processes a whole segment at once; online, each
frame is processed as it arrives, with per-body memory so that joint angles stay continuous
(the inverse kinematics picks the angle set nearest the previous frame's, thesis appendix A)
and joint velocities come from consecutive frames. The body frame is the thesis's (sec.
3.2): x forward, y to the body's left, z up, origin at the shoulder of the modelled arm.

The heading (the body's left, from the shoulder line) is low-pass filtered over time
(exponential forgetting with time constant ``heading_time_constant_s``): a per-frame heading
from two noisy shoulder points 0.35 m apart wobbles by degrees, which at arm's length is
centimetres of extra observation noise; the thesis fixed the frame per recording (sec. 3.2),
and ``ocr fit`` uses one heading per segment. The origin follows the shoulder every frame.
"""
from dataclasses import dataclass
import math
import zlib

import numpy as np

from ocr_nodes.core.tracking.bodyframe import frame_lateral, tracker_rotation
from ocr_nodes.core.tracking.ik import cross3, dot3, ik_arm3d_frame, Q_REF_3D


def body_seed(seed, body_id):
    """
    Return the random seed of one body's filter: ``seed + crc32(body_id)``.

    The recognizer node and ``ocr recognize`` both seed a body's filter with it, so the same
    bag and seed give the same posteriors online and offline.
    """
    return int(seed) + zlib.crc32(str(body_id).encode())


def arm_joint_names(side='r'):
    """Return the REP-155 style joint names of the 3D arm, in the order of eq. (A.1)."""
    return (f'{side}_shoulder_z', f'{side}_shoulder_y', f'{side}_shoulder_x', f'{side}_elbow')


@dataclass(frozen=True)
class ArmSample:
    """
    One processed frame of one body.

    Attributes
    ----------
    stamp
        measurement time (s)
    q
        (4,) joint angles (thz, thy, thx, the), eq. (A.1), continuous in time
    qd
        (4,) joint velocities from the previous frame (zeros on a body's first frame)
    hand
        (3,) hand (or wrist) position relative to the shoulder in the body frame (m): the
        observation y of eq. (4.1)
    elbow
        (3,) elbow position relative to the shoulder in the body frame (m)
    upper_arm_length
        tracked shoulder-elbow distance (m)
    forearm_length
        tracked elbow-hand distance (m)
    rotation
        (3, 3) rows are the body axes in the tracker frame
    shoulder
        (3,) shoulder position in the tracker frame

    """

    stamp: float
    q: np.ndarray
    qd: np.ndarray
    hand: np.ndarray
    elbow: np.ndarray
    upper_arm_length: float
    forearm_length: float
    rotation: np.ndarray
    shoulder: np.ndarray

    def to_tracker(self, points):
        """
        Express body-frame points (shoulder origin) in the tracker frame of this sample.

        Parameters
        ----------
        points : array_like, shape (..., 3)
            Points in the body frame relative to the shoulder (m), like ``hand``.

        Returns
        -------
        numpy.ndarray, shape (..., 3)
            The same points in the frame of the tracker's positions (m).

        """
        return self.shoulder + np.asarray(points, dtype=float) @ self.rotation


class ArmIngest:
    """
    Per-body online processing of :class:`ocr_nodes.core.tracking.skeleton.SkeletonFrame` objects.

    Parameters
    ----------
    side
        'r' or 'l': the arm modelled
    up
        the tracker frame's upward vertical
    heading_time_constant_s
        time constant of the heading filter (s); 0 = a new heading every frame

    """

    def __init__(self, side='r', up=(0.0, 0.0, 1.0), heading_time_constant_s=2.0):
        if side not in ('r', 'l'):
            raise ValueError(f"side must be 'r' or 'l', got {side!r}")
        up_unit = np.asarray(up, dtype=float)
        if up_unit.shape != (3,) or not np.linalg.norm(up_unit) > 0.0:
            raise ValueError(f'up must be a non-zero 3-vector, got {up!r}')
        up_unit = up_unit / np.linalg.norm(up_unit)
        self.side = side
        self.up = tuple(float(u) for u in up_unit)     # the unit vertical
        # the body's left when no joint pair gives a heading (body_frame's fallback)
        self._tracker_left = tuple(float(v) for v in tracker_rotation(up_unit)[1])
        self.heading_tau = float(heading_time_constant_s)
        self.previous = {}
        self.heading = {}

    def _filtered_left(self, body_id, stamp, left):
        """Blend this frame's left into the body's filtered heading; return the blend."""
        up = self.up
        prev = self.heading.get(body_id)
        if prev is not None and self.heading_tau > 0 and stamp > prev[0]:
            a = math.exp(-(stamp - prev[0]) / self.heading_tau)
            blend = [a * p + (1.0 - a) * v for p, v in zip(prev[1], left)]
            along = dot3(blend, up)
            blend = [b - along * u for b, u in zip(blend, up)]
            norm = math.sqrt(dot3(blend, blend))
            if norm > 1e-9:
                left = (blend[0] / norm, blend[1] / norm, blend[2] / norm)
        self.heading[body_id] = (stamp, left)
        return left

    def forget(self, body_id):
        """Drop a body's memory (it left the scene)."""
        self.previous.pop(body_id, None)
        self.heading.pop(body_id, None)

    def process(self, frame):
        """
        Process one validated frame; return an :class:`ArmSample` or None.

        None when the arm's shoulder, elbow and hand/wrist are not all present or the
        points are degenerate (coincident).

        The per-frame body frame of :func:`~ocr_nodes.core.tracking.bodyframe.body_frame`
        (its heading low-pass filtered, see the module) and the closed-form inverse
        kinematics of :func:`~ocr_nodes.core.tracking.ik.ik_arm3d`, in their one-frame
        forms (:func:`~ocr_nodes.core.tracking.bodyframe.frame_lateral`,
        :func:`~ocr_nodes.core.tracking.ik.ik_arm3d_frame`): tens of microseconds a frame
        where the batch functions' numpy calls cost half a millisecond, paid by the ingest
        node for every body and by every recognizer for its own.
        """
        s = self.side
        hand_name = f'{s}_hand' if frame.has(f'{s}_hand') else f'{s}_wrist'
        if not frame.has(f'{s}_shoulder', f'{s}_elbow', hand_name):
            return None
        joints = frame.joints
        _, left = frame_lateral(joints, s, self.up)
        left = self._filtered_left(frame.body_id, frame.stamp, left or self._tracker_left)
        up = self.up
        rows = (cross3(left, up), left, up)
        origin = [float(v) for v in joints[f'{s}_shoulder']]

        def in_body(point):
            d = [float(p) - o for p, o in zip(point, origin)]
            return tuple(dot3(r, d) for r in rows)

        elbow, hand = in_body(joints[f'{s}_elbow']), in_body(joints[hand_name])
        prev = self.previous.get(frame.body_id)
        q = ik_arm3d_frame(elbow, hand, prev.q if prev is not None else Q_REF_3D)
        if q is None or not all(map(math.isfinite, q)):
            return None
        q = np.array(q)
        if prev is not None and frame.stamp > prev.stamp:
            qd = (q - prev.q) / (frame.stamp - prev.stamp)
        else:
            qd = np.zeros(4)
        forearm = [h - e for h, e in zip(hand, elbow)]
        sample = ArmSample(
            stamp=frame.stamp, q=q, qd=qd, hand=np.array(hand), elbow=np.array(elbow),
            upper_arm_length=math.sqrt(dot3(elbow, elbow)),
            forearm_length=math.sqrt(dot3(forearm, forearm)),
            rotation=np.array(rows), shoulder=np.array(origin))
        self.previous[frame.body_id] = sample
        return sample


def replay_samples(track, side='r', gate=None, up=(0.0, 0.0, 1.0)):
    """
    Replay a recorded track through the online path (gate + ingest), frame by frame.

    This is exactly what the recognizer node does with live messages, so offline results
    (``ocr recognize``) and online results agree on the same bag.

    Parameters
    ----------
    track
        :class:`ocr_nodes.core.files.bags.SkeletonTrack`
    side
        arm modelled, 'r' or 'l'
    gate
        a :class:`~ocr_nodes.core.tracking.skeleton.FrameGate` (default: requires shoulder,
        elbow and hand of ``side``)
    up
        tracker vertical

    Returns
    -------
    list
        One :class:`ArmSample` per frame of the track, None for frames the gate rejected
        or the ingest could not process (prediction-only steps).

    """
    from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig
    if gate is None:
        gate = FrameGate(GateConfig(required=(f'{side}_shoulder', f'{side}_elbow',
                                              f'{side}_hand')))
    ingest = ArmIngest(side=side, up=up)
    samples = []
    names = list(track.joint_names)
    for k in range(len(track)):
        present = [j for j in range(len(names)) if np.all(np.isfinite(track.positions[k, j]))]
        conf = track.confidences[k, present]
        conf = conf if np.all(np.isfinite(conf)) else ()
        frame, _ = gate.accept(track.body_id, float(track.stamps[k]), track.frame_id,
                               [names[j] for j in present],
                               [track.positions[k, j] for j in present], conf)
        if frame is not None and frame.restarted:
            ingest.forget(track.body_id)      # the stream started again (as the nodes do)
        samples.append(ingest.process(frame) if frame is not None else None)
    return samples


def track_observations(track, side='r', gate=None, up=(0.0, 0.0, 1.0)):
    """
    Shoulder-relative hands of a recorded track, through the online path (:func:`replay_samples`).

    Parameters
    ----------
    track, side, gate, up
        As :func:`replay_samples`.

    Returns
    -------
    stamps : (T,) header stamps (s)
    hands : (T, 3) shoulder-relative hand in the body frame; NaN rows for frames the gate
        rejected or the ingest could not process (prediction-only steps)

    """
    hands = np.full((len(track), 3), np.nan)
    for k, sample in enumerate(replay_samples(track, side=side, gate=gate, up=up)):
        if sample is not None:
            hands[k] = sample.hand
    return np.asarray(track.stamps, dtype=float), hands
