"""
Tests of the minimum-jerk stream generator (ocr_nodes.core.sim.minjerk).

Closed form of Flash & Hogan's path, the elbow-swivel inverse kinematics, the labels and
the seeded reproducibility of the streams.
"""
import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.recognition.offline import track_observations
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.sim.minjerk import (arm_angles, draw_scenario, elbow_positions, hand_path,
                                        min_jerk, MinJerkConfig, PHASE_HOLD, PHASE_OUTWARD,
                                        PHASE_REST, PHASE_RETURN, REST_LABEL, scenario_track,
                                        shortened)
import pytest


def test_min_jerk_closed_form():
    x0, x1, duration = np.array([0.1, -0.2, -0.6]), np.array([0.4, 0.2, 0.2]), 0.8
    t = np.linspace(0.0, duration, 801)
    x, v, a = min_jerk(x0, x1, duration, t)
    np.testing.assert_allclose(x[0], x0, atol=1e-15)
    np.testing.assert_allclose(x[-1], x1, atol=1e-15)
    for k in (0, -1):
        np.testing.assert_allclose(v[k], 0.0, atol=1e-12)
        np.testing.assert_allclose(a[k], 0.0, atol=1e-12)
    distance = np.linalg.norm(x1 - x0)
    speed = np.linalg.norm(v, axis=1)
    assert np.argmax(speed) == 400                      # peak at T / 2
    assert speed.max() == pytest.approx(1.875 * distance / duration, rel=1e-12)
    # the derivatives are those of the position (central differences)
    h = t[1] - t[0]
    np.testing.assert_allclose((x[2:] - x[:-2]) / (2 * h), v[1:-1], atol=1e-4)
    np.testing.assert_allclose((v[2:] - v[:-2]) / (2 * h), a[1:-1], atol=1e-2)
    # a straight path: every point on the segment x0-x1
    u = (x - x0) @ (x1 - x0) / distance ** 2
    np.testing.assert_allclose(x, x0 + u[:, None] * (x1 - x0), atol=1e-12)
    assert np.all(np.diff(u) >= 0.0)


def test_elbow_and_joint_angles_put_the_arm_on_the_hand():
    arm = Arm3D(arm_params(1.62, 55.0))
    rng = np.random.default_rng(3)
    direction = rng.standard_normal((200, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    reach = arm.params.L1 + arm.params.L2
    hand = direction * rng.uniform(0.3, 0.97, (200, 1)) * reach
    elbow = elbow_positions(hand, arm.params.L1, arm.params.L2, swivel_out=0.4)
    np.testing.assert_allclose(np.linalg.norm(elbow, axis=1), arm.params.L1, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(hand - elbow, axis=1), arm.params.L2, atol=1e-12)
    # the elbow is on the preferred side of the shoulder-hand line
    pref = np.array([0.0, -0.4, -1.0])
    axis = hand / np.linalg.norm(hand, axis=1, keepdims=True)
    off = elbow - (elbow * axis).sum(axis=1, keepdims=True) * axis
    assert np.all(off @ pref >= -1e-12)
    # closed-form IK and forward kinematics round trip (one frame at a time: no continuity)
    scenario = draw_scenario(load_library().targets, np.random.default_rng(0))
    arm = scenario.arm()
    hand = hand * (scenario.height_m / 1.62)
    for k in range(0, 200, 20):
        q = arm_angles(scenario, hand[k:k + 1], arm)
        np.testing.assert_allclose(arm.fk(q), hand[k:k + 1], atol=1e-10)
        np.testing.assert_allclose(
            arm.elbow(q), elbow_positions(hand[k:k + 1], arm.params.L1, arm.params.L2,
                                          scenario.swivel_out), atol=1e-10)
    with pytest.raises(ValueError):
        elbow_positions([[2.0, 0.0, 0.0]], arm.params.L1, arm.params.L2)
    with pytest.raises(ValueError):
        draw_scenario([[0.4, 0.0, 0.0]], np.random.default_rng(0))


def test_scenarios_follow_their_ranges_and_labels():
    library = load_library()
    config = MinJerkConfig()
    heights = []
    for seed in range(6):
        sc = draw_scenario(library.targets, np.random.default_rng(seed), config)
        heights.append(sc.height_m)
        segs = sc.segments
        assert segs[0].phase == PHASE_REST and segs[-1].phase == PHASE_REST
        np.testing.assert_allclose([s.start_s for s in segs[1:]],
                                   [s.start_s + s.duration_s for s in segs[:-1]])
        for n, seg in enumerate(segs):
            if seg.phase in (PHASE_OUTWARD, PHASE_RETURN):
                assert 0.5 <= seg.duration_s <= 1.5
            if seg.phase == PHASE_OUTWARD:
                hold = segs[n + 1]
                assert hold.phase == PHASE_HOLD and hold.label == seg.label >= 0
                assert 0.2 <= hold.duration_s <= 1.5
                assert hold.start_m == hold.end_m == seg.end_m
                miss = np.linalg.norm(np.subtract(seg.end_m, library.targets[seg.label]))
                assert 0.01 - 1e-9 <= miss <= 0.08 + 1e-9
                # from rest or on from the previous target, never to the same target again
                before = segs[n - 1]
                assert before.phase in (PHASE_REST, PHASE_HOLD)
                assert seg.start_m == before.end_m
                if before.phase == PHASE_HOLD:
                    assert before.label != seg.label
            else:
                assert (seg.label == REST_LABEL) == (seg.phase in (PHASE_REST, PHASE_RETURN))
            if seg.phase == PHASE_RETURN:
                assert seg.end_m == sc.rest_m
        assert 0.005 <= sc.noise_std_m <= 0.03
    assert all(1.55 <= h <= 1.95 for h in heights) and np.ptp(heights) > 0.1
    # per-frame truth: the mode from the outward onset to the end of the hold
    times = np.arange(0.0, sc.duration_s, 0.01)
    hand, label, phase = hand_path(sc, times)
    for seg in sc.segments:
        inside = (times >= seg.start_s + 1e-9) & (times < seg.start_s + seg.duration_s - 1e-9)
        assert np.all(label[inside] == seg.label) and np.all(phase[inside] == seg.phase)
    np.testing.assert_allclose(hand[0], sc.rest_m)


def test_streams_are_seeded_and_what_the_recognizer_sees():
    library = load_library()
    sc = shortened(draw_scenario(library.targets, np.random.default_rng(11)), 2)
    assert sum(s.phase == PHASE_OUTWARD for s in sc.segments) == 2
    exact = scenario_track(sc, 30.0, noise=False)
    obs = track_observations(exact.track)
    np.testing.assert_allclose(obs.hand, exact.hand_m, atol=1e-9)
    assert obs.height_m == pytest.approx(sc.height_m, abs=1e-6)
    a, b = scenario_track(sc, 30.0), scenario_track(sc, 30.0)
    np.testing.assert_array_equal(a.track.positions, b.track.positions)
    np.testing.assert_array_equal(a.truth, exact.truth)
    err = a.track.positions - exact.track.positions
    assert np.nanstd(err) == pytest.approx(sc.noise_std_m, rel=0.1)
    other = shortened(draw_scenario(library.targets, np.random.default_rng(12)), 2)
    assert other.height_m != sc.height_m
    # rates: same path, sampled at 7 / 30 / 120 Hz
    for rate in (7.0, 120.0):
        s = scenario_track(sc, rate, noise=False)
        assert s.truth.size == pytest.approx(sc.duration_s * rate, abs=1.0)
        np.testing.assert_allclose(s.hand_m, hand_path(sc, s.track.times)[0])
    # the outward reach's peak speed at 120 Hz is Flash & Hogan's 1.875 D / T
    s = scenario_track(sc, 120.0, noise=False)
    seg = next(x for x in sc.segments if x.phase == PHASE_OUTWARD)
    inside = (s.track.times >= seg.start_s) & (s.track.times <= seg.start_s + seg.duration_s)
    speed = np.linalg.norm(np.diff(s.hand_m[inside], axis=0), axis=1) * 120.0
    dist = np.linalg.norm(np.subtract(seg.end_m, seg.start_m))
    assert speed.max() == pytest.approx(1.875 * dist / seg.duration_s, rel=0.01)


def test_dropouts_lose_the_hand():
    library = load_library()
    config = MinJerkConfig(dropout_range=(0.2, 0.2), burst_rate_hz=0.0)
    sc = shortened(draw_scenario(library.targets, np.random.default_rng(5), config), 1)
    s = scenario_track(sc, 30.0)
    lost = np.isnan(s.track.positions[:, s.track.joint_names.index('r_hand'), 0])
    assert 0.1 < lost.mean() < 0.3
    assert not np.any(np.isnan(s.track.positions[:, s.track.joint_names.index('r_elbow')]))
