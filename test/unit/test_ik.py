"""Body frame, inverse kinematics and smoothing of the IOC data path (thesis sec. 3.2)."""
import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm2d import Arm2D
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.tracking.bodyframe import arm_points, body_frame
from ocr_nodes.core.tracking.ik import (ik_arm2d, ik_arm3d, segment_directions_2d,
                                        segment_directions_3d, STRAIGHT_TOL)
from ocr_nodes.core.tracking.smoothing import smooth
import pytest


@pytest.fixture(scope='module')
def arm():
    return Arm3D(arm_params(1.75, 70.0))


@pytest.fixture(scope='module')
def arm2():
    return Arm2D(arm_params(1.65, 60.0))


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- 3D IK
def test_ik3d_round_trip_random_postures(arm):
    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, (500, 4))
    q[:, 3] = rng.uniform(0.05, 2.6, 500)          # elbow bent (no hyperextension)
    shoulder = np.zeros((500, 3))
    q_ik = ik_arm3d(shoulder, arm.elbow(q), arm.fk(q))
    np.testing.assert_allclose(arm.fk(q_ik), arm.fk(q), atol=1e-12)
    np.testing.assert_allclose(arm.elbow(q_ik), arm.elbow(q), atol=1e-12)
    np.testing.assert_allclose(q_ik[:, 3], q[:, 3], atol=1e-10)   # elbow angle is unique


def test_ik3d_single_frame_and_wrist_input(arm):
    q = np.array([0.3, -0.4, 1.2, 0.9])
    q_ik = ik_arm3d(np.zeros(3), arm.elbow(q), arm.wrist(q))      # wrist gives the forearm
    assert q_ik.shape == (4,)
    np.testing.assert_allclose(arm.fk(q_ik), arm.fk(q), atol=1e-12)


def test_ik3d_near_straight_arm(arm):
    rng = np.random.default_rng(2)
    q = rng.uniform(-np.pi, np.pi, (300, 4))
    q[:, 3] = 10.0 ** rng.uniform(-9, -2.5, 300)   # below and around the straight threshold
    e, h = arm.elbow(q), arm.fk(q)
    q_ik = ik_arm3d(np.zeros((300, 3)), e, h)
    # elbow exact; hand within the bound of the carried-over roll, 2 L2 sin(the)
    np.testing.assert_allclose(arm.elbow(q_ik), e, atol=1e-12)
    err = np.linalg.norm(arm.fk(q_ik) - h, axis=1)
    assert np.all(err <= 2.0 * arm.params.L2 * np.sin(q[:, 3]) + 1e-12)
    assert np.all(np.isfinite(q_ik))
    # with the threshold below the angles every frame is exact (to rounding: the forearm
    # plane comes from a vector of length sin(the))
    sel = q[:, 3] > 1e-6
    q_exact = ik_arm3d(np.zeros((300, 3)), e, h, straight_tol=1e-9)
    np.testing.assert_allclose(arm.fk(q_exact[sel]), h[sel], atol=1e-7)
    # an exactly straight arm: any roll reproduces the points
    q_s = np.array([[0.2, 0.1, 1.0, 0.0]])
    q_ik = ik_arm3d(np.zeros((1, 3)), arm.elbow(q_s), arm.fk(q_s))
    np.testing.assert_allclose(arm.fk(q_ik), arm.fk(q_s), atol=1e-12)


def test_ik3d_trajectory_is_continuous_through_wrapping_and_straight_elbow(arm):
    t = np.linspace(0.0, 1.0, 400)
    # thz and thx turn through +-pi several times; the elbow straightens twice
    q = np.stack([0.3 + 7.0 * t, -0.4 + 0.3 * np.sin(5 * t), 1.2 + 6.0 * t,
                  0.8 * np.abs(np.sin(6 * t)) + 1e-4], axis=1)
    q_ik = ik_arm3d(np.zeros((400, 3)), arm.elbow(q), arm.fk(q), q_ref=q[0])
    bent = np.sin(q[:, 3]) > STRAIGHT_TOL
    np.testing.assert_allclose(q_ik[bent], q[bent], atol=1e-9)     # unwrapped, no 2 pi jumps
    assert np.max(np.abs(np.diff(q_ik, axis=0))) < 0.1
    np.testing.assert_allclose(arm.fk(q_ik), arm.fk(q), atol=1e-4)  # straight frames: roll
    # interpolated across the straight band


def test_ik3d_gimbal_lock(arm):
    t = np.linspace(-1.0, 1.0, 101)
    q = np.stack([0.2 + 0.3 * t, -0.5 * np.pi + 0.2 * t, 0.4 - 0.5 * t, 0.7 + 0.2 * t],
                 axis=1)
    q[50, 1] = -0.5 * np.pi                          # exactly locked frame
    q_ik = ik_arm3d(np.zeros((101, 3)), arm.elbow(q), arm.fk(q), q_ref=q[0])
    np.testing.assert_allclose(arm.fk(q_ik), arm.fk(q), atol=1e-10)
    np.testing.assert_allclose(arm.elbow(q_ik), arm.elbow(q), atol=1e-10)
    assert np.max(np.abs(np.diff(q_ik, axis=0))) < 0.1


def test_ik3d_hyperextension_option(arm):
    t = np.linspace(0.0, 1.0, 200)
    q = np.stack([0.1 + 0 * t, -0.3 + 0 * t, 1.3 + 0.2 * t, 0.5 - t], axis=1)   # the -> -0.5
    e, h = arm.elbow(q), arm.fk(q)
    q_ik = ik_arm3d(np.zeros((200, 3)), e, h, q_ref=q[0], hyperextension=True)
    bent = np.abs(np.sin(q[:, 3])) > STRAIGHT_TOL
    np.testing.assert_allclose(q_ik[bent], q[bent], atol=1e-9)
    q_pos = ik_arm3d(np.zeros((200, 3)), e, h, q_ref=q[0])
    assert np.all(q_pos[:, 3] >= 0.0)
    np.testing.assert_allclose(arm.fk(q_pos[bent]), h[bent], atol=1e-12)
    err = np.linalg.norm(arm.fk(q_pos) - h, axis=1)
    assert np.all(err <= 2.0 * arm.params.L2 * STRAIGHT_TOL)


def test_ik3d_missing_points_give_nan(arm):
    q = np.tile([0.1, 0.2, 1.4, 0.5], (5, 1))
    e, h = arm.elbow(q), arm.fk(q)
    e[2] = np.nan
    q_ik = ik_arm3d(np.zeros((5, 3)), e, h)
    assert np.all(np.isnan(q_ik[2]))
    np.testing.assert_allclose(arm.fk(q_ik[[0, 1, 3, 4]]), h[[0, 1, 3, 4]], atol=1e-12)


def test_segment_directions_jacobians():
    rng = np.random.default_rng(3)
    for fun, nq in ((segment_directions_3d, 4), (segment_directions_2d, 2)):
        q = rng.uniform(-3, 3, (20, nq))
        _, _, dn_u, dn_f = fun(q)
        for j in range(nq):
            dq = np.zeros(nq)
            dq[j] = 1e-6
            up, down = fun(q + dq), fun(q - dq)
            np.testing.assert_allclose((up[0] - down[0]) / 2e-6, dn_u[:, :, j], atol=1e-8)
            np.testing.assert_allclose((up[1] - down[1]) / 2e-6, dn_f[:, :, j], atol=1e-8)
        # the directions alone (the inverse fit's trial steps): the same numbers, bit for bit
        n_u, n_f, none_u, none_f = fun(q, derivatives=False)
        full = fun(q)
        assert none_u is None and none_f is None
        assert np.array_equal(n_u, full[0]) and np.array_equal(n_f, full[1])


def test_segment_directions_match_model(arm, arm2):
    rng = np.random.default_rng(4)
    q = rng.uniform(-3, 3, (50, 4))
    n_u, n_f, _, _ = segment_directions_3d(q)
    np.testing.assert_allclose(n_u * arm.params.L1, arm.elbow(q), atol=1e-14)
    np.testing.assert_allclose(n_f * arm.params.L2, arm.fk(q) - arm.elbow(q), atol=1e-14)
    n_u, n_f, _, _ = segment_directions_2d(q[:, :2])
    np.testing.assert_allclose(n_u * arm2.params.L1, arm2.elbow(q[:, :2]), atol=1e-14)


# ----------------------------------------------------------------------------- planar IK
def test_ik2d_round_trip_and_unwrapping(arm2):
    t = np.linspace(0.0, 1.0, 300)
    q = np.stack([np.pi / 2 + 2.5 * t, 2.4 - 2.3 * t], axis=1)   # th1 passes pi (wrap)
    el = arm2.elbow(q)
    ha = arm2.fk(q)
    lift = np.zeros(300)
    pts = [np.stack([p[:, 0], lift + 0.02, p[:, 1]], axis=1) for p in (el, ha)]  # y ignored
    q_ik = ik_arm2d(np.zeros((300, 3)), pts[0], pts[1])
    np.testing.assert_allclose(q_ik, q, atol=1e-12)
    np.testing.assert_allclose(arm2.fk(q_ik), ha, atol=1e-12)


# ----------------------------------------------------------------------------- body frame
def _skeleton(rng, n=40):
    """Body-frame joints of a standing person (right shoulder at the origin)."""
    base = {
        'r_shoulder': np.zeros(3), 'l_shoulder': np.array([0.0, 0.36, 0.0]),
        'neck': np.array([0.0, 0.18, 0.08]), 'torso': np.array([0.0, 0.18, -0.3]),
        'r_elbow': np.array([0.1, -0.05, -0.3]), 'r_hand': np.array([0.4, -0.1, -0.25]),
    }
    wobble = 0.01 * rng.standard_normal((n, 3))
    return {k: v + (wobble if k.startswith('r_') and k != 'r_shoulder' else 0.0)
            for k, v in base.items()}


def test_body_frame_of_rotated_translated_skeleton():
    rng = np.random.default_rng(5)
    body = _skeleton(rng)
    rot = _rot_z(2.3)
    shift = np.array([1.5, -0.7, 1.2])
    world = {k: np.broadcast_to(v, (40, 3)) @ rot.T + shift for k, v in body.items()}
    for per_frame in (False, True):
        pts, frame = arm_points(world, per_frame=per_frame)
        assert frame.source == 'shoulders'
        np.testing.assert_allclose(pts['hand'], np.broadcast_to(body['r_hand'], (40, 3)),
                                   atol=1e-12)
        np.testing.assert_allclose(pts['elbow'], np.broadcast_to(body['r_elbow'], (40, 3)),
                                   atol=1e-12)
        np.testing.assert_allclose(pts['shoulder'], 0.0, atol=1e-12)
        np.testing.assert_allclose(frame.from_body(pts['hand']),
                                   np.broadcast_to(world['r_hand'], (40, 3)), atol=1e-12)
    assert np.all(np.isnan(pts['wrist']))                        # absent joint -> NaN


def test_body_frame_keeps_gravity_vertical_for_a_leaning_torso():
    rng = np.random.default_rng(6)
    body = _skeleton(rng)
    body['l_shoulder'] = np.array([0.0, 0.36, 0.05])              # shoulders tilted
    frame = body_frame({k: np.broadcast_to(v, (40, 3)) for k, v in body.items()})
    np.testing.assert_allclose(frame.rotation[:, 2], np.tile([0.0, 0.0, 1.0], (40, 1)),
                               atol=1e-15)


def test_body_frame_fallbacks():
    rng = np.random.default_rng(7)
    body = _skeleton(rng)
    rot = _rot_z(-0.8)
    world = {k: np.broadcast_to(v, (40, 3)) @ rot.T for k, v in body.items()}
    no_left = {k: v for k, v in world.items() if k != 'l_shoulder'}
    frame = body_frame(no_left)
    assert frame.source == 'neck'
    np.testing.assert_allclose(frame.rotation[0], rot.T, atol=1e-12)
    only_arm = {k: v for k, v in world.items() if k.startswith('r_')}
    frame = body_frame(only_arm)
    assert frame.source == 'tracker'
    np.testing.assert_allclose(frame.rotation[0], np.eye(3), atol=1e-15)
    # a tracker frame with y up (camera convention): z_body = tracker y
    frame = body_frame(only_arm, up=(0.0, 1.0, 0.0))
    np.testing.assert_allclose(frame.rotation[0, 2], [0.0, 1.0, 0.0], atol=1e-15)
    with pytest.raises(ValueError):
        body_frame({'l_shoulder': world['l_shoulder']})


def test_body_frame_median_heading_rejects_shoulder_noise():
    rng = np.random.default_rng(8)
    body = _skeleton(rng, n=200)
    rot = _rot_z(0.6)
    world = {k: np.broadcast_to(v, (200, 3)) @ rot.T for k, v in body.items()}
    world['l_shoulder'] = world['l_shoulder'] + 0.01 * rng.standard_normal((200, 3))
    frame = body_frame(world)
    heading = np.arctan2(frame.rotation[0, 0, 1], frame.rotation[0, 0, 0])
    assert abs(heading - 0.6) < 0.01                       # 1 cm noise on a 36 cm baseline


# ----------------------------------------------------------------------------- smoothing
def test_smoothing_cubic_is_reproduced_exactly():
    t = np.linspace(0.0, 0.9, 55)
    y = np.stack([1 + 2 * t - 3 * t ** 2 + 4 * t ** 3, -0.5 * t ** 3 + t], axis=1)
    fit = smooth(t, y)
    tt = np.linspace(0.0, 0.9, 101)
    np.testing.assert_allclose(fit(tt, 0)[:, 0], 1 + 2 * tt - 3 * tt ** 2 + 4 * tt ** 3,
                               atol=1e-9)
    np.testing.assert_allclose(fit(tt, 1)[:, 0], 2 - 6 * tt + 12 * tt ** 2, atol=1e-7)
    np.testing.assert_allclose(fit(tt, 2)[:, 0], -6 + 24 * tt, atol=1e-5)
    np.testing.assert_allclose(fit(tt, 2)[:, 1], -3 * tt, atol=1e-5)
    np.testing.assert_allclose(fit.edf, 4.0, atol=1e-3)          # GCV picks the cubic


def test_smoothing_sine_derivatives():
    t = np.linspace(0.0, 1.0, 121)
    y = np.sin(4.0 * t)
    fit = smooth(t, y)
    tt = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(fit(tt, 0)[:, 0], np.sin(4 * tt), atol=1e-6)
    np.testing.assert_allclose(fit(tt, 1)[:, 0], 4 * np.cos(4 * tt), atol=5e-4)
    np.testing.assert_allclose(fit(tt, 2)[:, 0], -16 * np.sin(4 * tt), atol=0.05)


def test_smoothing_noisy_sine_reduces_error():
    rng = np.random.default_rng(9)
    t = np.linspace(0.0, 1.0, 121)
    sigma = 0.01
    y = np.sin(4.0 * t) + sigma * rng.standard_normal(t.size)
    for lam in ('gcv', 'noise'):
        fit = smooth(t, y, lam=lam, noise_std=sigma)
        err0 = np.sqrt(np.mean((fit(t, 0)[:, 0] - np.sin(4 * t)) ** 2))
        assert err0 < 0.6 * sigma                           # better than the raw samples
        err1 = np.max(np.abs(fit(t[5:-5], 1)[:, 0] - 4 * np.cos(4 * t[5:-5])))
        assert err1 < 0.35                                  # 9 % of the velocity amplitude
        assert 4.0 < fit.edf[0] < 20.0


def test_smoothing_rejects_bad_input():
    t = np.linspace(0, 1, 10)
    with pytest.raises(ValueError):
        smooth(t[:3], t[:3])
    with pytest.raises(ValueError):
        smooth(t[::-1], t)
    bad = t.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError):
        smooth(t, bad)
    with pytest.raises(ValueError):
        smooth(t, t, lam='noise')
