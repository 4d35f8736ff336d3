"""
Validation of incoming skeleton frames: what a tracker can send, and what we accept.

Trackers send NaNs, infinities, absurd coordinates, arrays of different lengths, unknown
joint names, confidences outside [0, 1], repeated or out-of-order timestamps and bursts,
and their clocks jump (a frame stamped years ahead, a replayed bag that starts again).
:class:`FrameGate` turns one raw frame into a clean :class:`SkeletonFrame` or a rejection
reason, and counts both, so the nodes never crash on input and report what they dropped.

Each body has a clock: the stamp of its last accepted frame. A frame stamped after it (by
at most ``max_clock_jump_s``) is on the clock. A frame that is not (a duplicate, a frame
out of order, a frame far ahead or far behind) is rejected and leaves the clock as it is,
so one bad stamp cannot blind the body; but when ``restart_frames`` such frames in a row
follow each other (each after the one before, by at most ``max_clock_jump_s``), it is the
clock that was wrong or the stream that started again (a looped bag, a tracker restart):
the last of them is accepted as a restart of the body, whose state the nodes then drop.
The gate holds at most ``max_bodies`` bodies; a frame of one more is refused.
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


def _three_floats(point):
    """Return a joint position as a tuple of three floats, or None if it is not three numbers."""
    try:
        if isinstance(point, (str, bytes)):
            raise TypeError('text, not a point')
        x, y, z = point
        return float(x), float(y), float(z)
    except (TypeError, ValueError):
        # not three scalars (a wrong shape): numpy decides, as it always has, whether this
        # is a counted bad joint (None) or an error (text that is not a number)
        p = np.asarray(point, dtype=float)
        return tuple(float(v) for v in p) if p.shape == (3,) else None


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
    restarted
        the body's clock restarted on this frame (its stream jumped, see
        :class:`FrameGate`): state kept for the body (velocities, filters) is stale

    """

    body_id: str
    stamp: float
    frame_id: str
    joints: dict
    confidences: dict = field(default_factory=dict)
    restarted: bool = False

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
    max_clock_jump_s
        a frame stamped more than this after its body's clock is rejected as a clock jump
        (s); gaps in a stream must stay below it
    restart_frames
        frames in a row, off the body's clock but following each other, after which the
        body restarts on the last of them (at least 2, so one frame never restarts it)
    max_bodies
        bodies held at once; a frame of a further body is refused (``too_many_bodies``)

    """

    required: tuple = ('r_shoulder', 'r_elbow', 'r_hand')
    max_abs_coordinate_m: float = 50.0
    min_confidence: float = 0.1
    min_interval_s: float = 0.0
    max_clock_jump_s: float = 5.0
    restart_frames: int = 3
    max_bodies: int = 32

    def __post_init__(self):
        """Refuse settings the gate cannot work with (``ValueError`` naming the field)."""
        checks = (('max_abs_coordinate_m', self.max_abs_coordinate_m > 0),
                  ('min_confidence', 0.0 <= self.min_confidence <= 1.0),
                  ('min_interval_s', self.min_interval_s >= 0.0),
                  ('max_clock_jump_s', self.max_clock_jump_s > 0.0),
                  ('restart_frames', int(self.restart_frames) >= 2),
                  ('max_bodies', int(self.max_bodies) >= 1))
        for name, ok in checks:
            if not ok:
                raise ValueError(f'GateConfig.{name} = {getattr(self, name)!r} is out of range')


@dataclass
class _BodyClock:
    """A body's clock and the run of frames that disagree with it."""

    last: float
    run_last: float = None
    run: int = 0


class FrameGate:
    """
    Stateful per-body validator: clean frames pass, everything else is counted.

    ``accept`` returns ``(frame, None)`` or ``(None, reason)``. Reasons: ``malformed``
    (array lengths differ), ``empty``, ``bad_stamp`` (not finite), ``missing_joint``,
    ``too_many_bodies`` (a new body while ``max_bodies`` are held), ``stale_stamp`` (not
    after the body's clock: duplicates, frames out of order), ``clock_jump`` (further
    than ``max_clock_jump_s`` from the body's clock, ahead or behind) and ``burst``
    (closer than ``min_interval_s``). Dropped joints are counted as ``nonfinite_joint``,
    ``implausible_joint``, ``bad_confidence``, ``low_confidence``, ``unknown_joint``
    without rejecting the frame unless a required joint is lost. ``counts`` holds the
    totals (``frames`` = ``accepted`` + ``rejected``, ``restarts``); :meth:`take_period`
    returns the counts of each held body since its previous call.

    Parameters
    ----------
    config : GateConfig
        The acceptance rules; may be replaced at run time (``gate.config = ...``).

    """

    def __init__(self, config=GateConfig()):
        self.config = config
        self.counts = Counter()
        self.clocks = {}
        self.period = {}
        self.period_total = Counter()

    @property
    def bodies(self):
        """Return the ids of the bodies held (seen and not forgotten), in arrival order."""
        return list(self.clocks)

    @property
    def last_stamp(self):
        """Return {body id: stamp of its clock} (s)."""
        return {b: c.last for b, c in self.clocks.items()}

    def forget(self, body_id):
        """Drop the per-body state (a body that disappeared)."""
        self.clocks.pop(body_id, None)
        self.period.pop(body_id, None)

    def take_period(self):
        """
        Return the counts since the previous call and start a new period.

        Returns
        -------
        (dict, collections.Counter)
            {body id: Counter} for every held body (``frames``, ``accepted``,
            ``rejected``, ``restarts`` and the rejection reasons of that body's frames),
            and the same counts over all frames, those of unknown or refused bodies too.

        """
        bodies = {b: self.period.get(b, Counter()) for b in self.clocks}
        for c in bodies.values():
            c['frames'] = c['accepted'] + c['rejected']
        total = self.period_total
        self.period = {}
        self.period_total = Counter()
        return bodies, total

    def _count(self, body_id, *keys):
        """Count ``keys`` in the totals, and in the body's period when it is held."""
        own = self.period.setdefault(body_id, Counter()) if body_id in self.clocks else None
        for key in keys:
            self.counts[key] += 1
            self.period_total[key] += 1
            if own is not None and key != 'frames':
                own[key] += 1

    def _reject(self, body_id, reason):
        self._count(body_id, reason, 'rejected')
        return None, reason

    def admits(self, body_id, stamp):
        """
        Return whether a frame of a held body at ``stamp`` is on the body's clock.

        Parameters
        ----------
        body_id : str
            Tracked person.
        stamp : float
            Header stamp (s).

        Returns
        -------
        bool
            True when the body is held and the stamp is after its clock by at least
            ``min_interval_s`` and at most ``max_clock_jump_s``.

        """
        clock = self.clocks.get(body_id)
        if clock is None or not math.isfinite(stamp):
            return False
        gap = stamp - clock.last
        return 0.0 < gap <= self.config.max_clock_jump_s and gap >= self.config.min_interval_s

    def advance(self, body_id, stamp):
        """
        Move a held body's clock to ``stamp`` if :meth:`admits` it (a prediction-only step).

        Parameters
        ----------
        body_id : str
            Tracked person.
        stamp : float
            Stamp of a frame the caller steps on without accepting it (s).

        Returns
        -------
        bool
            Whether the clock moved.

        """
        if not self.admits(body_id, stamp):
            return False
        clock = self.clocks[body_id]
        clock.last, clock.run = float(stamp), 0
        return True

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
        self._count(body_id, 'frames')
        n = len(names)
        if len(positions) != n or len(confidences) not in (0, n):
            return self._reject(body_id, 'malformed')
        if n == 0:
            return self._reject(body_id, 'empty')
        if not math.isfinite(stamp):
            return self._reject(body_id, 'bad_stamp')
        joints, confs = {}, {}
        for k, name in enumerate(names):
            if name not in KNOWN_JOINTS:
                self.counts['unknown_joint'] += 1
            xyz = _three_floats(positions[k])
            if xyz is None or not all(map(math.isfinite, xyz)):
                self.counts['nonfinite_joint'] += 1
                continue
            if max(map(abs, xyz)) > cfg.max_abs_coordinate_m:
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
            joints[name] = np.array(xyz)
        if any(r not in joints for r in cfg.required):
            return self._reject(body_id, 'missing_joint')
        clock = self.clocks.get(body_id)
        restarted = False
        if clock is None:
            if len(self.clocks) >= cfg.max_bodies:
                return self._reject(body_id, 'too_many_bodies')
            self.clocks[body_id] = _BodyClock(last=float(stamp))
        else:
            gap = stamp - clock.last
            if 0.0 < gap <= cfg.max_clock_jump_s:
                clock.run = 0
                if gap < cfg.min_interval_s:
                    return self._reject(body_id, 'burst')
                clock.last = float(stamp)
            else:
                follows = (clock.run > 0 and clock.run_last < stamp
                           <= clock.run_last + cfg.max_clock_jump_s)
                clock.run = clock.run + 1 if follows else 1
                clock.run_last = float(stamp)
                if clock.run < cfg.restart_frames:
                    far = abs(gap) > cfg.max_clock_jump_s
                    return self._reject(body_id, 'clock_jump' if far else 'stale_stamp')
                clock.last, clock.run, restarted = float(stamp), 0, True
                self._count(body_id, 'restarts')
        self._count(body_id, 'accepted')
        return SkeletonFrame(body_id, float(stamp), frame_id, joints, confs,
                             restarted=restarted), None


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
