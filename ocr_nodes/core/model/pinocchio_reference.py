"""
Pinocchio models and URDF of the arm: the reference rigid-body implementation.

The same :class:`~ocr_nodes.core.model.anthropometrics.ArmParams` as the CasADi models
(:mod:`ocr_nodes.core.model.arm3d`, :mod:`ocr_nodes.core.model.arm2d`) are turned into

* ``build_model_3d``: three revolute joints z, y, x at the shoulder (zero-length links, the
  chain form of the product of exponentials (A.4)), then the elbow revolute about z at
  (0, -L1, 0); link inertias at their CoM (0, -l_i, 0); gravity (0, 0, -g). Frames
  ``elbow``, ``wrist`` and ``hand`` (hand = e of eq. (A.5)).
* ``build_model_2d``: two revolute joints about -y in the x-z plane, so that positive angles
  follow eqs. (B.1)-(B.6) (th1 = upper arm angle with the horizontal, th2 = elbow angle;
  links point along -x at q = 0); frame ``hand`` at (-L2, 0, 0) of the lower arm.
* ``urdf_3d``: a URDF of the 3D arm with REP-155 style names (``r_shoulder`` root,
  ``r_upperarm``, ``r_forearm``, ``r_wrist``, ``r_hand``; joints ``r_shoulder_z``,
  ``r_shoulder_y``, ``r_shoulder_x``, ``r_elbow``) for robot_state_publisher and RViz.
  ``side='l'`` mirrors the arm in the x-z plane (same q gives the mirrored pose).

``python -m ocr_nodes.core.model.pinocchio_reference config/arm_r.urdf`` regenerates the
shipped URDF of the default subject (H = 1.75 m, m = 70 kg).
"""
import math
import sys

import numpy as np
from ocr_nodes.core.model.anthropometrics import default_params
import pinocchio as pin


def _inertia(mass, com, tensor):
    return pin.Inertia(float(mass), np.asarray(com, dtype=float), np.asarray(tensor, dtype=float))


def _add_frame(model, name, joint_id, translation):
    placement = pin.SE3(np.eye(3), np.asarray(translation, dtype=float))
    model.addFrame(pin.Frame(name, joint_id, placement, pin.FrameType.OP_FRAME))


def build_model_3d(params):
    """
    Pinocchio model of the 3D arm of appendix A.

    Parameters
    ----------
    params : ArmParams
        Arm parameters.

    Returns
    -------
    pinocchio.Model
        Joints ``shoulder_z``, ``shoulder_y``, ``shoulder_x``, ``elbow`` (q as in eq. (A.1)),
        frames ``elbow``, ``wrist``, ``hand``; gravity (0, 0, -g).

    """
    model = pin.Model()
    model.name = 'arm3d'
    model.gravity = pin.Motion(np.array([0.0, 0.0, -params.g]), np.zeros(3))
    parent = 0
    for name, joint in (('shoulder_z', pin.JointModelRZ()), ('shoulder_y', pin.JointModelRY()),
                        ('shoulder_x', pin.JointModelRX())):
        parent = model.addJoint(parent, joint, pin.SE3.Identity(), name)
    model.appendBodyToJoint(parent, _inertia(params.m1, [0.0, -params.l1, 0.0], params.I1),
                            pin.SE3.Identity())
    elbow = model.addJoint(parent, pin.JointModelRZ(),
                           pin.SE3(np.eye(3), np.array([0.0, -params.L1, 0.0])), 'elbow')
    model.appendBodyToJoint(elbow, _inertia(params.m2, [0.0, -params.l2, 0.0], params.I2),
                            pin.SE3.Identity())
    _add_frame(model, 'elbow', elbow, [0.0, 0.0, 0.0])
    _add_frame(model, 'wrist', elbow, [0.0, -params.forearm_length, 0.0])
    _add_frame(model, 'hand', elbow, [0.0, -params.L2, 0.0])
    return model


def build_model_2d(params):
    """
    Pinocchio model of the planar arm of appendix B.

    Parameters
    ----------
    params : ArmParams
        Arm parameters; the planar dynamics only see the moments about the y axis, which
        are the transverse cylinder moments (the links lie along -x at q = 0).

    Returns
    -------
    pinocchio.Model
        Joints ``shoulder`` and ``elbow`` about (0, -1, 0), frame ``hand``; gravity
        (0, 0, -g). Positions (x, z) of the frames match eq. (B.1).

    """
    model = pin.Model()
    model.name = 'arm2d'
    model.gravity = pin.Motion(np.array([0.0, 0.0, -params.g]), np.zeros(3))
    axis = np.array([0.0, -1.0, 0.0])

    def link_inertia(mass, com, tensor):
        # cylinder along x: axial moment on x, transverse moments on y and z
        tensor = np.asarray(tensor, dtype=float)
        rotated = np.diag([tensor[1, 1], tensor[0, 0], tensor[2, 2]])
        return _inertia(mass, [-com, 0.0, 0.0], rotated)

    shoulder = model.addJoint(0, pin.JointModelRevoluteUnaligned(axis), pin.SE3.Identity(),
                              'shoulder')
    model.appendBodyToJoint(shoulder, link_inertia(params.m1, params.l1, params.I1),
                            pin.SE3.Identity())
    elbow = model.addJoint(shoulder, pin.JointModelRevoluteUnaligned(axis),
                           pin.SE3(np.eye(3), np.array([-params.L1, 0.0, 0.0])), 'elbow')
    model.appendBodyToJoint(elbow, link_inertia(params.m2, params.l2, params.I2),
                            pin.SE3.Identity())
    _add_frame(model, 'elbow', elbow, [0.0, 0.0, 0.0])
    _add_frame(model, 'wrist', elbow, [-params.forearm_length, 0.0, 0.0])
    _add_frame(model, 'hand', elbow, [-params.L2, 0.0, 0.0])
    return model


def _fmt(value):
    return repr(float(value))


def _vec(values):
    return ' '.join(_fmt(v) for v in values)


def urdf_3d(params, side='r'):
    """
    URDF of the 3D arm with REP-155 style link and joint names.

    Parameters
    ----------
    params : ArmParams
        Arm parameters (lengths, CoM, masses, inertia tensors, radii for the visuals).
    side : {'r', 'l'}
        Right arm (the thesis's model, arm along -y in the reference pose) or left arm
        (mirror image in the x-z plane: offsets along +y, the z and x rotation axes
        reversed, so the same q gives the mirrored pose).

    Returns
    -------
    str
        URDF text. Root link ``<side>_shoulder`` (the shoulder frame of appendix A);
        revolute joints ``<side>_shoulder_z``, ``<side>_shoulder_y``, ``<side>_shoulder_x``,
        ``<side>_elbow``; links ``<side>_upperarm``, ``<side>_forearm`` (carrying the
        lower-arm = forearm + hand mass), fixed frames ``<side>_wrist`` and ``<side>_hand``
        (the hand point e of eq. (A.5)).

    """
    if side not in ('r', 'l'):
        raise ValueError(f"side must be 'r' or 'l', got {side!r}")
    sign = -1.0 if side == 'r' else 1.0  # direction of the arm along y in the reference pose
    mirror = 1.0 if side == 'r' else -1.0  # z and x rotation axes flip under the mirror
    s = side
    hand_length = params.L2 - params.forearm_length

    def inertial(mass, com, tensor):
        t = np.asarray(tensor, dtype=float)
        return (f'    <inertial>\n'
                f'      <origin xyz="{_vec([0.0, sign * com, 0.0])}" rpy="0 0 0"/>\n'
                f'      <mass value="{_fmt(mass)}"/>\n'
                f'      <inertia ixx="{_fmt(t[0, 0])}" ixy="{_fmt(t[0, 1])}" '
                f'ixz="{_fmt(t[0, 2])}" iyy="{_fmt(t[1, 1])}" iyz="{_fmt(t[1, 2])}" '
                f'izz="{_fmt(t[2, 2])}"/>\n'
                f'    </inertial>\n')

    def cylinder(length, radius, colour):
        return (f'    <visual>\n'
                f'      <origin xyz="{_vec([0.0, sign * length / 2.0, 0.0])}" '
                f'rpy="{_fmt(math.pi / 2.0)} 0 0"/>\n'
                f'      <geometry><cylinder length="{_fmt(length)}" '
                f'radius="{_fmt(radius)}"/></geometry>\n'
                f'      <material name="{colour}"/>\n'
                f'    </visual>\n')

    def joint(name, kind, parent, child, xyz, axis=None, limit=None):
        text = (f'  <joint name="{name}" type="{kind}">\n'
                f'    <parent link="{parent}"/>\n'
                f'    <child link="{child}"/>\n'
                f'    <origin xyz="{_vec(xyz)}" rpy="0 0 0"/>\n')
        if axis is not None:
            text += f'    <axis xyz="{_vec(axis)}"/>\n'
        if limit is not None:
            text += (f'    <limit lower="{_fmt(limit[0])}" upper="{_fmt(limit[1])}" '
                     f'effort="200.0" velocity="30.0"/>\n')
        return text + '  </joint>\n'

    shoulder_limit = (-math.pi, math.pi)
    elbow_limit = (-0.2, 2.8)  # flexion is positive the (forearm towards +x)
    parts = [
        '<?xml version="1.0"?>\n',
        '<!-- Two-link arm of Ganesh (2009), appendix A; generated by\n'
        '     ocr_nodes.core.model.pinocchio_reference.urdf_3d from Winter (1990)\n'
        '     anthropometrics:\n'
        f'     H = {params.height} m, m = {params.mass} kg. Do not edit by hand. -->\n',
        f'<robot name="{s}_arm">\n',
        '  <material name="upper"><color rgba="0.20 0.45 0.80 1.0"/></material>\n',
        '  <material name="lower"><color rgba="0.85 0.55 0.20 1.0"/></material>\n',
        '  <material name="hand"><color rgba="0.90 0.80 0.60 1.0"/></material>\n',
        f'  <link name="{s}_shoulder">\n'
        f'    <visual><geometry><sphere radius="{_fmt(params.r1)}"/></geometry>'
        f'<material name="upper"/></visual>\n'
        f'  </link>\n',
        f'  <link name="{s}_shoulder_z_link"/>\n',
        f'  <link name="{s}_shoulder_y_link"/>\n',
        f'  <link name="{s}_upperarm">\n' + inertial(params.m1, params.l1, params.I1)
        + cylinder(params.L1, params.r1, 'upper') + '  </link>\n',
        f'  <link name="{s}_forearm">\n' + inertial(params.m2, params.l2, params.I2)
        + cylinder(params.forearm_length, params.r2, 'lower') + '  </link>\n',
        f'  <link name="{s}_wrist">\n' + cylinder(hand_length, 0.6 * params.r2, 'hand')
        + '  </link>\n',
        f'  <link name="{s}_hand"/>\n',
        joint(f'{s}_shoulder_z', 'revolute', f'{s}_shoulder', f'{s}_shoulder_z_link',
              [0.0, 0.0, 0.0], [0.0, 0.0, mirror], shoulder_limit),
        joint(f'{s}_shoulder_y', 'revolute', f'{s}_shoulder_z_link', f'{s}_shoulder_y_link',
              [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], shoulder_limit),
        joint(f'{s}_shoulder_x', 'revolute', f'{s}_shoulder_y_link', f'{s}_upperarm',
              [0.0, 0.0, 0.0], [mirror, 0.0, 0.0], shoulder_limit),
        joint(f'{s}_elbow', 'revolute', f'{s}_upperarm', f'{s}_forearm',
              [0.0, sign * params.L1, 0.0], [0.0, 0.0, mirror], elbow_limit),
        joint(f'{s}_wrist_fixed', 'fixed', f'{s}_forearm', f'{s}_wrist',
              [0.0, sign * params.forearm_length, 0.0]),
        joint(f'{s}_hand_fixed', 'fixed', f'{s}_wrist', f'{s}_hand',
              [0.0, sign * hand_length, 0.0]),
        '</robot>\n',
    ]
    return ''.join(parts)


def write_urdf(path, params, side='r'):
    """
    Write :func:`urdf_3d` to a file.

    Parameters
    ----------
    path : str or os.PathLike
        Output file.
    params : ArmParams
        Arm parameters.
    side : {'r', 'l'}
        Which arm.

    """
    with open(path, 'w', encoding='utf-8') as handle:
        handle.write(urdf_3d(params, side=side))


if __name__ == '__main__':
    write_urdf(sys.argv[1] if len(sys.argv) > 1 else 'config/arm_r.urdf', default_params())
