"""
Validation of incoming skeleton frames: what a tracker can send, and what we accept.

Trackers send NaNs, infinities, absurd coordinates, arrays of different lengths, unknown
joint names, confidences outside [0, 1], repeated or out-of-order timestamps and bursts.
:class:`FrameGate` turns one raw frame into a clean :class:`SkeletonFrame` or a rejection
reason, and counts both, so the nodes never crash on input and report what they dropped.
"""
from collections import Counter
from dataclasses import dataclass, field
import math

import numpy as np

KNOWN_JOINTS = frozenset((
    'head', 'neck', 'torso', 'pelvis', 'spine_chest', 'spine_navel',
    'r_clavicle', 'r_shoulder', 'r_elbow', 'r_wrist', 'r_hand', 'r_handtip', 'r_thumb',
    'l_clavicle', 'l_shoulder', 'l_elbow', 'l_wrist', 'l_hand', 'l_handtip', 'l_thumb',
    'r_hip', 'r_knee', 'r_ankle', 'r_foot', 'l_hip', 'l_knee', 'l_ankle', 'l_foot',
    'nose', 'r_eye', 'l_eye', 'r_ear', 'l_ear',
))


@dataclass(frozen=True)
class SkeletonFrame:
    """
    One validated skeleton frame of one body.

    Attributes
    ----------
    body_id
        tracked person
    stamp
        measurement time in seconds (header.stamp)
    frame_id
        frame of the positions
    joints
        joint name -> (3,) position in metres (only finite, plausible, trusted joints)
    confidences
        joint name -> confidence in [0, 1] (joints without a confidence are absent)

    """

    body_id: str
    stamp: float
    frame_id: str
    joints: dict
    confidences: dict = field(default_factory=dict)

    def has(self, *names):
        """Return True when every named joint is present."""
        return all(n in self.joints for n in names)

    def point(self, name):
        """Return the (3,) position of joint ``name``."""
        return self.joints[name]


@dataclass(frozen=True)
class GateConfig:
    """
    Acceptance rules of :class:`FrameGate`.

    Attributes
    ----------
    required
        joints every accepted frame must have (after dropping bad joints)
    max_abs_coordinate_m
        coordinates beyond this magnitude are implausible for a person and dropped
    min_confidence
        joints tracked with a lower confidence are dropped
    min_interval_s
        frames of one body closer in time than this are rejected as a burst/duplicate

    """

    required: tuple = ('r_shoulder', 'r_elbow', 'r_hand')
    max_abs_coordinate_m: float = 50.0
    min_confidence: float = 0.1
    min_interval_s: float = 0.0


class FrameGate:
    """
    Stateful per-body validator: clean frames pass, everything else is counted.

    ``accept`` returns ``(frame, None)`` or ``(None, reason)``. Reasons: ``malformed``
    (array lengths differ), ``empty``, ``missing_joint``, ``stale_stamp`` (not after the
    previous accepted frame of the body, so duplicates and time going backwards),
    ``burst`` (closer than ``min_interval_s``) and ``bad_stamp``. Dropped joints are counted
    as ``nonfinite_joint``, ``implausible_joint``, ``bad_confidence``, ``low_confidence``,
    ``unknown_joint`` without rejecting the frame unless a required joint is lost.
    """

    def __init__(self, config=GateConfig()):
        self.config = config
        self.counts = Counter()
        self.last_stamp = {}

    def forget(self, body_id):
        """Drop the per-body state (a body that disappeared)."""
        self.last_stamp.pop(body_id, None)

    def _reject(self, reason):
        self.counts[reason] += 1
        self.counts['rejected'] += 1
        return None, reason

    def accept(self, body_id, stamp, frame_id, names, positions, confidences=()):
        """
        Validate one raw frame.

        Parameters
        ----------
        body_id
            tracked person
        stamp
            header stamp in seconds
        frame_id
            frame of the positions
        names
            joint names (sequence of str)
        positions
            sequence of (x, y, z), same length as ``names``
        confidences
            empty, or one confidence per joint

        Returns
        -------
        (SkeletonFrame or None, reason or None)

        """
        cfg = self.config
        n = len(names)
        if len(positions) != n or len(confidences) not in (0, n):
            return self._reject('malformed')
        if n == 0:
            return self._reject('empty')
        if not math.isfinite(stamp):
            return self._reject('bad_stamp')
        joints, confs = {}, {}
        for k, name in enumerate(names):
            if name not in KNOWN_JOINTS:
                self.counts['unknown_joint'] += 1
            p = np.asarray(positions[k], dtype=float)
            if p.shape != (3,) or not np.all(np.isfinite(p)):
                self.counts['nonfinite_joint'] += 1
                continue
            if np.max(np.abs(p)) > cfg.max_abs_coordinate_m:
                self.counts['implausible_joint'] += 1
                continue
            if len(confidences):
                c = float(confidences[k])
                if not (0.0 <= c <= 1.0):
                    self.counts['bad_confidence'] += 1
                    continue
                if c < cfg.min_confidence:
                    self.counts['low_confidence'] += 1
                    continue
                confs[name] = c
            joints[name] = p
        if any(r not in joints for r in cfg.required):
            return self._reject('missing_joint')
        last = self.last_stamp.get(body_id)
        if last is not None:
            if stamp <= last:
                return self._reject('stale_stamp')
            if stamp - last < cfg.min_interval_s:
                return self._reject('burst')
        self.last_stamp[body_id] = stamp
        self.counts['accepted'] += 1
        return SkeletonFrame(body_id, float(stamp), frame_id, joints, confs), None


#: Azure Kinect Body Tracking SDK joint ids (k4abt_joint_id_t) -> REP-155 style names
AZURE_KINECT_JOINTS = {
    0: 'pelvis', 1: 'spine_navel', 2: 'spine_chest', 3: 'neck', 4: 'l_clavicle',
    5: 'l_shoulder', 6: 'l_elbow', 7: 'l_wrist', 8: 'l_hand', 9: 'l_handtip', 10: 'l_thumb',
    11: 'r_clavicle', 12: 'r_shoulder', 13: 'r_elbow', 14: 'r_wrist', 15: 'r_hand',
    16: 'r_handtip', 17: 'r_thumb', 18: 'l_hip', 19: 'l_knee', 20: 'l_ankle', 21: 'l_foot',
    22: 'r_hip', 23: 'r_knee', 24: 'r_ankle', 25: 'r_foot', 26: 'head', 27: 'nose',
    28: 'l_eye', 29: 'l_ear', 30: 'r_eye', 31: 'r_ear',
}


def parse_joint_map(entries):
    """
    Parse ``["12:r_shoulder", ...]`` into {12: 'r_shoulder'}; empty = Azure Kinect map.

    Raises ValueError naming the first malformed entry.
    """
    if not entries:
        return dict(AZURE_KINECT_JOINTS)
    out = {}
    for e in entries:
        key, sep, name = str(e).partition(':')
        if not sep or not key.strip().lstrip('-').isdigit() or not name.strip():
            raise ValueError(f'joint map entry {e!r} is not "<marker id>:<joint name>"')
        out[int(key)] = name.strip()
    return out


def group_markers(markers, joint_map, id_stride=100):
    """
    Group skeleton markers (Azure Kinect ROS driver style) into per-body raw frames.

    Parameters
    ----------
    markers
        iterable of (marker_id, stamp_s, frame_id, (x, y, z)); the driver numbers markers
        ``body_id * id_stride + joint_id``
    joint_map
        joint id -> joint name (see :func:`parse_joint_map`)
    id_stride
        marker ids per body

    Returns
    -------
    list of (body_id, stamp, frame_id, names, positions), one per body, for
    :meth:`FrameGate.accept`; markers with unmapped joint ids are left out.

    """
    bodies = {}
    for marker_id, stamp, frame_id, xyz in markers:
        body, joint = divmod(int(marker_id), int(id_stride))
        name = joint_map.get(joint)
        if name is None:
            continue
        b = bodies.setdefault(body, [stamp, frame_id, [], []])
        b[0] = max(b[0], stamp)
        b[2].append(name)
        b[3].append(tuple(xyz))
    return [(str(k), v[0], v[1], v[2], v[3]) for k, v in sorted(bodies.items())]
