"""
Arm angles in ROS4HRI's human_description naming reproduce the arm's segment directions.

The reference is the URDF itself: ros4hri/human_description ``urdf/human-tpl.xacro``
(commit 70669df), whose arm macro chains, for the right arm (``reflect = -1``),
``r_y_shoulder`` about +z, ``r_p_shoulder`` about -x, ``r_r_shoulder`` about -z, the upper
arm along -z of its link, then ``r_elbow`` about -y and the forearm along -z; the left arm
(``reflect = 1``) about -z, +x, +z and -y. The chains are written out here from those axes,
independently of the conversion.
"""
import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.model.human_description import (human_description_joint_names,
                                                    to_human_description)
import pytest

#: joint axes of the URDF's arm macro, in chain order (y, p, r shoulder, elbow)
URDF_AXES = {'r': [(0, 0, 1), (-1, 0, 0), (0, 0, -1), (0, -1, 0)],
             'l': [(0, 0, -1), (1, 0, 0), (0, 0, 1), (0, -1, 0)]}
DOWN = np.array([0.0, 0.0, -1.0])      # both segments lie along -z of their links


def _axis_angle(axis, angle):
    """Rodrigues' rotation about a unit axis."""
    k = np.asarray(axis, dtype=float)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def _urdf_directions(side, angles):
    """Upper-arm and forearm unit directions of the URDF chain at ``angles``."""
    rot = np.eye(3)
    for axis, angle in zip(URDF_AXES[side][:3], angles[:3]):
        rot = rot @ _axis_angle(axis, angle)
    upper = rot @ DOWN
    fore = rot @ _axis_angle(URDF_AXES[side][3], angles[3]) @ DOWN
    return upper, fore


def _model_directions(arm, q):
    elbow, hand = arm.elbow(q), arm.fk(q)
    return elbow / np.linalg.norm(elbow), (hand - elbow) / np.linalg.norm(hand - elbow)


@pytest.mark.parametrize('side', ['r', 'l'])
def test_segment_directions_match_the_urdf_chain(side):
    arm = Arm3D(arm_params(1.75, 70.0))
    rng = np.random.default_rng(3)
    qs = np.c_[rng.uniform(-np.pi, np.pi, (200, 3)), rng.uniform(0.05, 2.6, 200)]
    qs = np.r_[qs, [[0.0, 0.0, 0.5 * np.pi, 0.1],       # hanging arm: the singular pose
                    [0.3, 0.0, 0.5 * np.pi, 1.2],
                    [0.0, 0.0, 0.0, 0.4],              # arm out to the side
                    [0.5 * np.pi, 0.0, 0.0, 0.8]]]     # arm forward
    angles = to_human_description(qs, side)
    assert angles.shape == qs.shape
    assert np.all(angles[:, 1] >= -1e-12)               # the p >= 0 branch
    np.testing.assert_array_equal(angles[:, 3], qs[:, 3])     # same elbow angle
    for q, a in zip(qs, angles):
        want_upper, want_fore = _model_directions(arm, q)
        upper, fore = _urdf_directions(side, a)
        np.testing.assert_allclose(upper, want_upper, atol=1e-9)
        np.testing.assert_allclose(fore, want_fore, atol=1e-9)


def test_named_poses():
    # the arm hanging is all zeros; raised forward (flexion) is y = pi/2, p = pi/2 on the
    # right arm; held out to the side (abduction) is y = 0, p = pi/2
    hanging = to_human_description([0.0, 0.0, 0.5 * np.pi, 0.3])
    np.testing.assert_allclose(hanging, [0.0, 0.0, 0.0, 0.3], atol=1e-12)
    side = to_human_description([0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(side[:2], [0.0, 0.5 * np.pi], atol=1e-12)
    arm = Arm3D(arm_params(1.75, 70.0))
    q_forward = np.array([0.5 * np.pi, 0.0, 0.0, 0.0])
    assert np.allclose(arm.fk(q_forward) / np.linalg.norm(arm.fk(q_forward)), [1, 0, 0])
    np.testing.assert_allclose(to_human_description(q_forward)[:2], [0.5 * np.pi] * 2,
                               atol=1e-12)


def test_names_carry_the_body_id():
    assert human_description_joint_names('r', 'b7') == (
        'r_y_shoulder_b7', 'r_p_shoulder_b7', 'r_r_shoulder_b7', 'r_elbow_b7')
    assert human_description_joint_names('l', 'ann')[0] == 'l_y_shoulder_ann'
    with pytest.raises(ValueError):
        to_human_description([0, 0, 0, 0], side='x')
