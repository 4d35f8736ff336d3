"""The online ingest's one-frame forms against the batch body frame and inverse kinematics."""
import math

import numpy as np
from ocr_nodes.core.tracking.bodyframe import arm_points, body_frame, BodyFrame, frame_lateral
from ocr_nodes.core.tracking.ik import ik_arm3d, ik_arm3d_frame, Q_REF_3D
from ocr_nodes.core.tracking.ingest import ArmIngest
from ocr_nodes.core.tracking.skeleton import SkeletonFrame
import pytest


def _reference_process(state, frame, side, up, tau):
    """ArmIngest.process written with the batch functions (the form it had before)."""
    joints = {n: np.asarray(p, dtype=float)[None, :] for n, p in frame.joints.items()}
    hand_name = f'{side}_hand' if f'{side}_hand' in frame.joints else f'{side}_wrist'
    bf = body_frame(joints, side=side, up=up, per_frame=True)
    rot = bf.rotation[0]
    left, up_axis = rot[1], rot[2]
    prev = state.get('heading')
    if prev is not None and tau > 0 and frame.stamp > prev[0]:
        a = np.exp(-(frame.stamp - prev[0]) / tau)
        blend = a * prev[1] + (1.0 - a) * left
        blend -= np.dot(blend, up_axis) * up_axis
        if np.linalg.norm(blend) > 1e-9:
            left = blend / np.linalg.norm(blend)
    state['heading'] = (frame.stamp, left)
    rotation = np.stack([np.cross(left, up_axis), left, up_axis])
    bf = BodyFrame(rotation=rotation[None], origin=bf.origin, source=bf.source, side=side)
    pts, _ = arm_points(joints, side=side, frame=bf)
    elbow, hand = pts['elbow'][0], pts[hand_name.split('_', 1)[1]][0]
    q = ik_arm3d(np.zeros(3), elbow, hand, q_ref=state.get('q', Q_REF_3D))
    state['q'] = q
    return q, hand, elbow, rotation


def _skeleton(rng, side, up, straight=False):
    """Return a random standing skeleton, turned, with ``up`` as its vertical."""
    # an orthonormal frame whose third axis is up
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    frame = np.stack([a, np.cross(up, a), up])
    heading = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(heading), np.sin(heading)
    left = c * frame[0] + s * frame[1]
    fwd = np.cross(left, up)
    sign = 1.0 if side == 'r' else -1.0
    own = rng.uniform(-2, 2, 3)
    other = own + sign * 0.36 * left + 0.02 * rng.standard_normal(3)
    upper = -up + 0.8 * rng.standard_normal(3)
    upper *= 0.3 / np.linalg.norm(upper)
    fore = upper if straight else rng.standard_normal(3)
    fore *= 0.28 / np.linalg.norm(fore)
    elbow = own + upper
    joints = {f'{side}_shoulder': own, f'{side}_elbow': elbow, f'{side}_hand': elbow + fore,
              f"{'l' if side == 'r' else 'r'}_shoulder": other,
              'neck': 0.5 * (own + other) + 0.1 * up, 'torso': 0.5 * (own + other) - 0.3 * up,
              'head': 0.5 * (own + other) + 0.3 * up + 0.05 * fwd}
    return joints


@pytest.mark.parametrize('side,up', [('r', (0.0, 0.0, 1.0)), ('l', (0.0, 0.0, 1.0)),
                                     ('r', (0.0, 1.0, 0.0)), ('l', (0.3, -0.2, 0.9))])
@pytest.mark.parametrize('drop', [(), ('l_shoulder', 'r_shoulder'), ('neck',),
                                  ('l_shoulder', 'r_shoulder', 'neck'),
                                  ('l_shoulder', 'r_shoulder', 'neck', 'torso')])
def test_process_matches_the_batch_functions(side, up, drop):
    rng = np.random.default_rng(7)
    up_unit = np.asarray(up) / np.linalg.norm(up)
    ingest, state = ArmIngest(side=side, up=up), {}
    own = f'{side}_shoulder'
    for k in range(60):
        joints = _skeleton(rng, side, up_unit, straight=(k % 7 == 3))
        joints = {n: p for n, p in joints.items() if n not in drop or n == own}
        frame = SkeletonFrame('0', 0.033 * k, 'world', joints)
        sample = ingest.process(frame)
        q, hand, elbow, rotation = _reference_process(state, frame, side, up, 2.0)
        np.testing.assert_allclose(sample.q, q, atol=1e-9)
        np.testing.assert_allclose(sample.hand, hand, atol=1e-12)
        np.testing.assert_allclose(sample.elbow, elbow, atol=1e-12)
        np.testing.assert_allclose(sample.rotation, rotation, atol=1e-12)
        np.testing.assert_array_equal(sample.shoulder, joints[own])
        assert sample.upper_arm_length == pytest.approx(np.linalg.norm(elbow), abs=1e-12)
        assert sample.forearm_length == pytest.approx(np.linalg.norm(hand - elbow), abs=1e-12)


def test_frame_lateral_matches_body_frame():
    rng = np.random.default_rng(3)
    up = np.array([0.0, 0.0, 1.0])
    for side in ('r', 'l'):
        for _ in range(100):
            joints = _skeleton(rng, side, up)
            source, left = frame_lateral(joints, side, tuple(up))
            bf = body_frame({n: p[None] for n, p in joints.items()}, side=side,
                            per_frame=True)
            assert source == bf.source
            np.testing.assert_allclose(left, bf.rotation[0, 1], atol=1e-12)
    # a shoulder line narrower than min_width gives no heading from the shoulders
    joints = {'r_shoulder': np.zeros(3), 'l_shoulder': np.array([0.0, 0.01, 0.5])}
    assert frame_lateral(joints, 'r', (0.0, 0.0, 1.0)) == ('tracker', None)


def test_ik_frame_matches_ik_arm3d_at_straight_arm_gimbal_lock_and_wrap():
    rng = np.random.default_rng(5)
    cases = [(rng.standard_normal(3), rng.standard_normal(3)) for _ in range(300)]
    cases += [(np.array([0.0, -0.3, 0.0]), np.array([0.0, -0.58, 0.0])),     # straight
              (np.array([0.3, 0.0, 0.0]), np.array([0.58, 0.0, 0.0])),       # straight, x
              (np.array([0.0, -0.3, 0.0]), np.array([0.0, -0.3, -0.28])),    # gimbal lock
              (np.array([0.0, -0.3, 0.0]), np.array([0.0, -0.3, 0.28]))]
    q_prev = Q_REF_3D
    for elbow, hand in cases:
        q = ik_arm3d_frame(tuple(elbow), tuple(elbow + hand), q_prev)
        ref = ik_arm3d(np.zeros(3), elbow, elbow + hand, q_ref=q_prev)
        np.testing.assert_allclose(q, ref, atol=1e-9)
        q_prev = q
    assert ik_arm3d_frame((0.0, 0.0, 0.0), (0.1, 0.0, 0.0)) is None         # coincident
    assert ik_arm3d_frame((0.1, 0.0, 0.0), (0.1, 0.0, 0.0)) is None
    assert ik_arm3d_frame((math.nan, 0.0, 0.0), (0.1, 0.0, 0.0)) is None


def test_arm_ingest_refuses_a_bad_side_or_vertical():
    with pytest.raises(ValueError, match='side'):
        ArmIngest(side='x')
    with pytest.raises(ValueError, match='up'):
        ArmIngest(up=(0.0, 0.0, 0.0))
