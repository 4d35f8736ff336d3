"""
The arm angles in the joint naming of ROS4HRI's ``human_description`` URDF.

ROS4HRI (REP-155) describes a person with the URDF of the ``human_description`` package
(``urdf/human-tpl.xacro``); its arm joints, for a body ``<id>``, are, from the torso:

=====================  ==========================  =====================================
joint                  axis (right arm / left)     what it does from the arm hanging
=====================  ==========================  =====================================
``r_y_shoulder_<id>``  +z / -z (``l_y_shoulder``)  turns the plane the arm is raised in
``r_p_shoulder_<id>``  -x / +x                     raises the arm (positive: out and up)
``r_r_shoulder_<id>``  -z / +z, along the arm      rolls the upper arm about itself
``r_elbow_<id>``       -y / -y                     flexes the elbow (0 = straight)
=====================  ==========================  =====================================

with the upper arm and the forearm along -z of their links, so all zeros is the arm
hanging at the side. The arm of appendix A (:mod:`ocr_nodes.core.model.arm3d`) has
R1 = Rz(thz) Ry(thy) Rx(thx) with the upper arm along -y and the elbow axis along z, so
all zeros is the arm held out to the side and the hanging arm is thx = pi/2. Both bend the
forearm towards the x axis of the upper-arm link, so their upper-arm links differ by the
constant rotation C = Rx(-pi/2) (z of theirs = y of ours) and the elbow angles are the
same: ``r_elbow`` = the. The shoulder angles follow from

    Rz(thz) Ry(thy) Rx(thx) Rx(-pi/2) = Rz(Y) Rx(P) Rz(Q)

(proper z-x-z Euler angles) as ``y = Y, p = -P, r = -Q`` for the right arm and
``y = -Y, p = P, r = Q`` for the left (the left chain is the right one mirrored in the
sagittal plane), taking the solution with ``p >= 0``. At p = 0 (the arm hanging straight
down) y and r turn about the same axis and only their sum is defined: y is set to 0. The
map is exact for the directions of both segments (their lengths are each model's own);
the URDF's joint limits are not enforced. Velocities are not mapped: near the hanging arm
the z-x-z rates are unbounded.
"""
import numpy as np

#: joint naming of published JointStates: the arm model's names (config/arm_r.urdf) or
#: ROS4HRI's human_description
JOINT_NAMINGS = ('model', 'ros4hri')
DEFAULT_JOINT_NAMING = JOINT_NAMINGS[0]

_SINGULAR = 1e-9


def human_description_joint_names(side, body_name):
    """
    Return the human_description names of the four arm joints of one body.

    Parameters
    ----------
    side : {'r', 'l'}
        The arm.
    body_name : str
        The body's id as it appears in the URDF and its topics (``humans/bodies/<id>/``).

    Returns
    -------
    tuple of str
        ``<side>_y_shoulder_<id>``, ``<side>_p_shoulder_<id>``, ``<side>_r_shoulder_<id>``,
        ``<side>_elbow_<id>``, in the order of :func:`to_human_description`.

    """
    return tuple(f'{side}_{joint}_{body_name}'
                 for joint in ('y_shoulder', 'p_shoulder', 'r_shoulder', 'elbow'))


def _rotation_zyx(thz, thy, thx):
    """Rz(thz) Ry(thy) Rx(thx), stacked over the leading dimensions, (..., 3, 3)."""
    cz, sz = np.cos(thz), np.sin(thz)
    cy, sy = np.cos(thy), np.sin(thy)
    cx, sx = np.cos(thx), np.sin(thx)
    return np.stack([
        np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], axis=-1),
        np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], axis=-1),
        np.stack([-sy, cy * sx, cy * cx], axis=-1)], axis=-2)


def to_human_description(q, side='r'):
    """
    Convert angles of the 3D arm (eq. (A.1)) to the human_description arm joints.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        (thz, thy, thx, the) in rad.
    side : {'r', 'l'}
        The arm the angles are of (its shoulder is the origin of the body frame).

    Returns
    -------
    numpy.ndarray, shape (..., 4)
        (y_shoulder, p_shoulder, r_shoulder, elbow) in rad, p_shoulder >= 0.

    Raises
    ------
    ValueError
        When ``side`` is not 'r' or 'l'.

    """
    if side not in ('r', 'l'):
        raise ValueError(f"side must be 'r' or 'l', got {side!r}")
    q = np.asarray(q, dtype=float)
    # M = R1 Rx(-pi/2): the columns of R1 are (x, y, z) -> (x, -z, y)
    r1 = _rotation_zyx(q[..., 0], q[..., 1], q[..., 2])
    m = np.stack([r1[..., :, 0], -r1[..., :, 2], r1[..., :, 1]], axis=-1)
    # M = Rz(Y) Rx(P) Rz(Q): M[2, 2] = cos P, column 2 = (sin Y sin P, -cos Y sin P, cos P),
    # row 2 = (sin P sin Q, sin P cos Q, cos P); the branch with sign(P) = -1 (right) or +1
    sign = -1.0 if side == 'r' else 1.0
    cos_p = np.clip(m[..., 2, 2], -1.0, 1.0)
    sin_p = sign * np.sqrt(np.maximum(1.0 - cos_p ** 2, 0.0))
    p_angle = np.arctan2(sin_p, cos_p)
    singular = np.abs(sin_p) < _SINGULAR
    safe = np.where(singular, 1.0, sin_p)
    yaw = np.where(singular, 0.0, np.arctan2(m[..., 0, 2] / safe, -m[..., 1, 2] / safe))
    # at P = 0 (or pi) M = Rz(Y + Q) (or Rz(Y) Rx(pi) Rz(Q)): all of the turn in Q
    q_singular = np.arctan2(m[..., 1, 0], m[..., 0, 0]) * np.where(cos_p > 0, 1.0, -1.0)
    roll = np.where(singular, q_singular,
                    np.arctan2(m[..., 2, 0] / safe, m[..., 2, 1] / safe))
    if side == 'r':
        out = (yaw, -p_angle, -roll)
    else:
        out = (-yaw, p_angle, roll)
    return np.stack([*out, q[..., 3]], axis=-1)
