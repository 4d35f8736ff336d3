"""
Body frame of a tracked person and shoulder-relative arm points (thesis sec. 3.2).

The arm models (appendices A and B) live in a base frame at the shoulder with x forward,
y to the body's left and z up, and gravity along -z. The thesis transformed the motion-capture
markers into that frame "such that the x axis points forward and the y axis is in the plane
of the body from right to left", keeping z the upward vertical of the capture system, and
shifted the origin to the shoulder joint (Fig. 2.1, Fig. 3.1). This module does the same for
a skeleton stream:

* z is the tracker's vertical (``up``, default +z of the track frame). It is *not* tilted
  with the torso: the dynamics assume gravity along -z of the base frame, so a leaning
  subject must not rotate gravity.
* y is the horizontal part of the right-to-left shoulder line, from both shoulders when
  present, else from the shoulder and the neck, else from the shoulder and the torso, else
  the tracker's own y (the frame then is the tracker frame, source ``'tracker'``).
* x = y cross z (forward).
* The origin is the shoulder of the arm being modelled (``side='r'`` or ``'l'``), per frame.

By default one rotation is used for the whole segment (the median heading over its frames:
a subject standing still does not turn, and averaging removes the shoulder-marker noise from
the rotation); ``per_frame=True`` recomputes it at every frame.
"""
from dataclasses import dataclass
import math

import numpy as np

ARM_JOINTS = ('shoulder', 'elbow', 'wrist', 'hand')
SOURCES = ('shoulders', 'neck', 'torso', 'tracker')


@dataclass(frozen=True)
class BodyFrame:
    """
    Body frames of a skeleton track, one per frame.

    Attributes
    ----------
    rotation : numpy.ndarray
        (T, 3, 3); row i is body axis i (x forward, y left, z up) in the track frame, so
        ``p_body = rotation @ (p_track - origin)``.
    origin : numpy.ndarray
        (T, 3) shoulder position in the track frame (NaN where the shoulder is missing).
    source : str
        Which joints fixed the heading: 'shoulders', 'neck', 'torso' or 'tracker'.
    side : str
        'r' or 'l', the arm whose shoulder is the origin.

    """

    rotation: np.ndarray
    origin: np.ndarray
    source: str
    side: str = 'r'

    def to_body(self, points):
        """
        Express track-frame points in the body frame.

        Parameters
        ----------
        points : array_like
            (T, 3) one point per frame, or (T, J, 3) several.

        Returns
        -------
        numpy.ndarray
            Same shape, body-frame coordinates (m).

        """
        p = np.asarray(points, dtype=float)
        if p.ndim == 2:
            return np.einsum('tij,tj->ti', self.rotation, p - self.origin)
        return np.einsum('tij,tkj->tki', self.rotation, p - self.origin[:, None, :])

    def from_body(self, points):
        """
        Express body-frame points in the track frame (inverse of :meth:`to_body`).

        Parameters
        ----------
        points : array_like
            (T, 3) or (3,) body-frame point(s); a single point is applied at every frame.

        Returns
        -------
        numpy.ndarray
            (T, 3) track-frame coordinates.

        """
        p = np.broadcast_to(np.asarray(points, dtype=float), self.origin.shape)
        return np.einsum('tji,tj->ti', self.rotation, p) + self.origin


def _unit(v, axis=-1):
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    with np.errstate(invalid='ignore', divide='ignore'):
        return v / n


def _horizontal(v, up):
    return v - np.einsum('...i,i->...', v, up)[..., None] * up


def _lateral_pairs(joints, side):
    """
    Return the joint pairs that give the body's left, in order of preference.

    Each is ``(source, a, b, sign)``: ``sign (b - a)`` points right to left (both shoulders,
    then the neck and then the torso, each with the own and then the other shoulder).
    """
    sh_r, sh_l = joints.get('r_shoulder'), joints.get('l_shoulder')
    own, other = (sh_r, sh_l) if side == 'r' else (sh_l, sh_r)
    sign = 1.0 if side == 'r' else -1.0
    pairs = []
    if sh_r is not None and sh_l is not None:
        pairs.append(('shoulders', sh_r, sh_l, 1.0))
    for name in ('neck', 'torso'):
        centre = joints.get(name)
        if centre is not None and own is not None:
            # own shoulder -> body centre points to the left for the right arm
            pairs.append((name, own, centre, sign))
        if centre is not None and other is not None:
            pairs.append((name, centre, other, sign))
    return pairs


def _lateral_candidates(joints, side, up):
    """Right-to-left horizontal vectors per frame from the available joint pairs."""
    return [(src, _horizontal(np.asarray(sgn * (b - a), dtype=float), up))
            for src, a, b, sgn in _lateral_pairs(joints, side)]


def _axes_from_lateral(y, up):
    y = _unit(_horizontal(y, up))
    z = np.broadcast_to(up, y.shape)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-2)


def tracker_rotation(up):
    """
    Body axes (rows) when nothing fixes the heading: the tracker's y (or up x x) as y.

    ``up`` is the tracker's unit vertical, a (3,) array.
    """
    y = _horizontal(np.array([0.0, 1.0, 0.0]), up)
    if np.linalg.norm(y) < 1e-6:   # the tracker's y is vertical: left = up x forward
        y = np.cross(up, _unit(_horizontal(np.array([1.0, 0.0, 0.0]), up)))
    return _axes_from_lateral(y, up)


def body_frame(joints, side='r', up=(0.0, 0.0, 1.0), per_frame=False, min_width=0.05):
    """
    Body frame (sec. 3.2, Fig. 2.1) from skeleton joints in a tracker frame.

    Parameters
    ----------
    joints : mapping of str to array_like
        Joint name (REP-155: r_shoulder, l_shoulder, neck, torso, ...) -> (T, 3) positions
        in the tracker frame, NaN where missing.
    side : {'r', 'l'}
        Arm whose shoulder is the origin.
    up : array_like, shape (3,)
        Upward vertical of the tracker frame (gravity is along -up).
    per_frame : bool
        False (default): one heading for the whole track (median over frames); True: one
        per frame (frames without a heading reuse the nearest frame's).
    min_width : float
        Shortest horizontal joint-pair distance (m) accepted as a heading.

    Returns
    -------
    BodyFrame
        Rotation (T, 3, 3) and shoulder origin (T, 3).

    Raises
    ------
    ValueError
        If ``side`` is not 'r'/'l', the shoulder joint is absent, or ``up`` is zero.

    """
    if side not in ('r', 'l'):
        raise ValueError(f"side must be 'r' or 'l', got {side!r}")
    up = np.asarray(up, dtype=float)
    if not np.linalg.norm(up) > 0.0:
        raise ValueError('up must be a non-zero vector')
    up = up / np.linalg.norm(up)
    joints = {k: np.atleast_2d(np.asarray(v, dtype=float)) for k, v in joints.items()}
    key = side + '_shoulder'
    if key not in joints:
        raise ValueError(f'joint {key!r} missing: the body frame needs the shoulder')
    origin = joints[key]
    n = origin.shape[0]
    rot = np.broadcast_to(tracker_rotation(up), (n, 3, 3)).copy()
    source = 'tracker'
    candidates = _lateral_candidates(joints, side, up)
    if per_frame:
        done = np.zeros(n, dtype=bool)
        used = []
        for src, v in candidates:
            wide = np.linalg.norm(v, axis=-1) > min_width
            ok = ~done & np.all(np.isfinite(v), axis=-1) & wide
            if np.any(ok):
                rot[ok] = _axes_from_lateral(v[ok], up)
                done |= ok
                used.append(src)
        if used:
            source = used[0]
            if not np.all(done):   # nearest frame that had a heading
                idx = np.flatnonzero(done)
                nearest = idx[np.abs(np.arange(n)[:, None] - idx[None, :]).argmin(axis=1)]
                rot = rot[nearest]
    else:
        for src, v in candidates:
            ok = np.all(np.isfinite(v), axis=-1) & (np.linalg.norm(v, axis=-1) > min_width)
            if np.any(ok):
                heading = _unit(v[ok])
                # median heading angle about `up`, measured from the first frame's
                ref = heading[0]
                ref_perp = np.cross(up, ref)
                ang = np.arctan2(heading @ ref_perp, heading @ ref)
                a = float(np.median(ang))
                y = np.cos(a) * ref + np.sin(a) * ref_perp
                rot = np.broadcast_to(_axes_from_lateral(y, up), (n, 3, 3)).copy()
                source = src
                break
    return BodyFrame(rotation=rot, origin=origin, source=source, side=side)


def frame_lateral(joints, side, up, min_width=0.05):
    """
    Return the body's left in one frame, as :func:`body_frame` with ``per_frame=True``.

    The online ingest's form, in plain floating point (a frame costs microseconds, not the
    numpy overhead of the batch function); ``test_bodyframe`` checks it against
    :func:`body_frame`.

    Parameters
    ----------
    joints : mapping of str to sequence of 3 floats
        One frame's finite joint positions in the tracker frame.
    side : {'r', 'l'}
        Arm whose shoulder is the origin.
    up : sequence of 3 floats
        The tracker's vertical, of unit length.
    min_width : float
        Shortest horizontal joint-pair distance (m) accepted as a heading.

    Returns
    -------
    (source, left)
        Which joints fixed the heading (see :data:`SOURCES`) and the unit horizontal
        right-to-left direction; ``('tracker', None)`` when none does.

    """
    for source, a, b, sgn in _lateral_pairs(joints, side):
        v = [sgn * (float(b[i]) - float(a[i])) for i in range(3)]
        along = v[0] * up[0] + v[1] * up[1] + v[2] * up[2]
        v = [v[i] - along * up[i] for i in range(3)]
        width = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        if width > min_width and math.isfinite(width):
            return source, (v[0] / width, v[1] / width, v[2] / width)
    return 'tracker', None


def track_joints(track):
    """
    Return a track's joints as a dict name -> (T, 3).

    Parameters
    ----------
    track : SkeletonTrack
        Track from :func:`ocr_nodes.core.files.bags.read_skeleton_bag`.

    Returns
    -------
    dict
        Joint name -> (T, 3) positions (NaN where missing).

    """
    return {name: track.positions[:, j, :] for j, name in enumerate(track.joint_names)}


def arm_points(joints, side='r', up=(0.0, 0.0, 1.0), per_frame=False, frame=None):
    """
    Shoulder, elbow, wrist and hand of one arm in the body frame.

    Parameters
    ----------
    joints : mapping of str to array_like, or SkeletonTrack
        Tracker-frame joints (see :func:`body_frame`) or a track.
    side : {'r', 'l'}
        Which arm.
    up : array_like
        Tracker vertical.
    per_frame : bool
        Heading per frame instead of per track (see :func:`body_frame`).
    frame : BodyFrame, optional
        A body frame computed before (otherwise computed here).

    Returns
    -------
    points : dict
        'shoulder', 'elbow', 'wrist', 'hand' -> (T, 3) body-frame positions (m), NaN where
        the joint is missing; the shoulder is the origin. Joints absent from the track are
        all-NaN.
    frame : BodyFrame
        The body frame used.

    """
    if hasattr(joints, 'positions') and hasattr(joints, 'joint_names'):
        joints = track_joints(joints)
    if frame is None:
        frame = body_frame(joints, side=side, up=up, per_frame=per_frame)
    n = frame.origin.shape[0]
    points = {}
    for name in ARM_JOINTS:
        p = joints.get(f'{side}_{name}')
        if p is None:
            points[name] = np.full((n, 3), np.nan)
        else:
            points[name] = frame.to_body(np.atleast_2d(np.asarray(p, dtype=float)))
    return points, frame
