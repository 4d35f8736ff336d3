"""
Tests of the recognition layer of thesis ch. 4.

Primitive library, metrics, initialisation IK, label alignment, receding-horizon transition,
recognizer and demo data.
"""
import math

import numpy as np
from ocr_nodes.core.anthropometrics import arm_params
from ocr_nodes.core.arm3d import Arm3D
from ocr_nodes.core.demo_data import body_points, mode_schedule, world_transform
from ocr_nodes.core.offline_recognition import align_labels
from ocr_nodes.core.primitives import (
    library_from_dict, library_to_dict, load_library, PrimitiveLibraryError, switching_matrix)
from ocr_nodes.core.recognition_metrics import (
    accuracy, confusion_matrix, frames_from_switch, score, switch_latencies)
from ocr_nodes.core.recognizer import sample_postures_2d, sample_postures_3d
import pytest
import yaml


# ---------------------------------------------------------------- primitive library
def test_default_library_is_four_ideal_reaches_in_front():
    lib = load_library()
    assert lib.n_modes == 4 and lib.arm == '3d'
    assert {p.action for p in lib.primitives} == {'reach'}
    assert lib.subject.mass_kg == 70.0
    for p in lib.primitives:
        assert 3.0 <= math.log10(p.w_p) <= 4.0
        assert 2.0 <= math.log10(p.w_v) <= 3.0
        assert p.target[0] > 0.2  # in front of the body
        assert np.linalg.norm(p.target) < 0.44 * lib.subject.height_m  # reachable
    targets = lib.targets
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(targets) for b in targets[i + 1:]]
    assert min(gaps) > 0.25


def test_switching_matrix_eq_4_2():
    lib = load_library()
    p = lib.switching_matrix()
    np.testing.assert_allclose(np.diag(p), 1.0 - 1.0 / 10.0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    off = p[~np.eye(4, dtype=bool)]
    np.testing.assert_allclose(off, (1.0 / 10.0) / 3.0)
    np.testing.assert_allclose(lib.switching_matrix(20.0)[0, 0], 0.95)
    assert switching_matrix(1, 10.0).tolist() == [[1.0]]
    with pytest.raises(ValueError):
        switching_matrix(3, 1.0)


def _lib_dict():
    return library_to_dict(load_library())


def test_library_round_trip_and_plain_weights():
    lib = load_library()
    again = library_from_dict(_lib_dict())
    assert again.mode_names == lib.mode_names
    np.testing.assert_allclose(again.targets, lib.targets)
    np.testing.assert_allclose([p.w_p for p in again.primitives],
                               [p.w_p for p in lib.primitives])
    data = _lib_dict()
    entry = data['library']['modes'][0]
    del entry['log10_w_p']
    entry['w_p'] = 2500.0
    assert library_from_dict(data).primitives[0].w_p == 2500.0
    assert lib.index('reach_low_left') == 3
    with pytest.raises(KeyError, match='unknown mode'):
        lib.index('wave')


@pytest.mark.parametrize('mutate, message', [
    (lambda d: d.pop('library'), 'top-level key'),
    (lambda d: d['library'].update(arm='4d'), 'library.arm'),
    (lambda d: d['library'].update(modes=[]), 'non-empty list'),
    (lambda d: d['library']['modes'][1].update(name='reach_high_right'), 'duplicate'),
    (lambda d: d['library']['modes'][0].update(target_m=[0.4, 0.1]), 'target_m'),
    (lambda d: d['library']['modes'][0].update(target_m=[2.0, 0.0, 0.0]), 'beyond'),
    (lambda d: d['library']['modes'][0].update(action='wave'), 'action'),
    (lambda d: d['library']['modes'][0].update(action='punch'), 'planar'),
    (lambda d: d['library']['modes'][0].update(w_p=100.0), 'exactly one'),
    (lambda d: d['library']['modes'][0].update(log10_w_v='high'), 'expected a number'),
    (lambda d: d['library']['modes'][0].update(colour='red'), 'unknown key'),
    (lambda d: d['library']['switching'].update(mean_dwell_steps=0.5), 'mean_dwell_steps'),
    (lambda d: d['library']['subject'].update(height_m=17.5), 'human height'),
    (lambda d: d['library']['subject'].update(mass_kg=-70), 'must be > 0'),
])
def test_bad_libraries_give_clear_errors(mutate, message):
    data = _lib_dict()
    mutate(data)
    with pytest.raises(PrimitiveLibraryError, match=message):
        library_from_dict(data, source='test.yaml')


def test_bad_files(tmp_path):
    with pytest.raises(PrimitiveLibraryError, match='no such file'):
        load_library(tmp_path / 'missing.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('library: [unclosed\n')
    with pytest.raises(PrimitiveLibraryError, match='not valid YAML'):
        load_library(bad)
    good = tmp_path / 'good.yaml'
    good.write_text(yaml.safe_dump(_lib_dict()))
    lib = load_library(good)
    assert lib.source == str(good) and lib.n_modes == 4


# ---------------------------------------------------------------- metrics
def test_metrics_on_a_hand_made_sequence():
    truth = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2])
    pred = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 0, 2, 2, 2])
    assert accuracy(pred, truth) == pytest.approx(12 / 15)
    conf = confusion_matrix(pred, truth, 3)
    assert conf.tolist() == [[4, 0, 0], [2, 3, 0], [1, 0, 5]]
    assert switch_latencies(pred, truth).tolist() == [2.0, 0.0]
    np.testing.assert_array_equal(frames_from_switch(truth)[[0, 3, 4, 6, 9, 14]],
                                  [4, 1, 0, 2, 0, 5])
    sc = score(pred, truth, 3, times=np.arange(15) / 10.0, window_frames=1)
    assert sc['errors'] == 3
    assert sc['errors_near_switch'] == 2 and sc['errors_far_from_switch'] == 1
    assert sc['accuracy_away_from_switches'] == pytest.approx(8 / 9)
    assert score(pred, truth, 3, window_frames=2)['errors_near_switch'] == 3
    assert sc['latency_frames_median'] == 1.0 and sc['latency_s_median'] == pytest.approx(0.1)
    assert sc['undetected_switches'] == 0
    # unlabelled frames are ignored; a never-detected switch is NaN
    truth2 = np.array([0, 0, -1, 1, 1])
    pred2 = np.array([0, 0, 1, 0, 0])
    assert accuracy(pred2, truth2) == 0.5
    assert np.isnan(switch_latencies(np.zeros(5, int), np.array([0, 0, 1, 1, 1]))[0])


def test_align_labels_nearest_within_half_a_frame():
    frames = np.arange(10) / 30.0
    labels_t = frames[::2] + 0.002
    modes = ['a', 'b', 'c', 'a', 'zzz']
    truth = align_labels(frames, labels_t, modes, ('a', 'b', 'c'))
    assert truth.tolist() == [0, -1, 1, -1, 2, -1, 0, -1, -1, -1]
    truth_all = align_labels(frames, frames, ['b'] * 10, ('a', 'b'))
    assert truth_all.tolist() == [1] * 10


# ---------------------------------------------------------------- initialisation IK
@pytest.mark.parametrize('hand', [(0.40, -0.20, 0.20), (0.45, 0.20, -0.15),
                                  (0.05, -0.05, -0.70), (0.30, -0.35, 0.0)])
def test_posture_samples_put_the_hand_on_the_observation(hand):
    params = arm_params(1.75, 70.0)
    arm = Arm3D(params)
    q = sample_postures_3d(params, hand, 300, np.random.default_rng(1))
    np.testing.assert_allclose(arm.fk(q), np.tile(hand, (300, 1)), atol=1e-9)
    assert np.all(q[:, 3] >= 0.0) and np.all(q[:, 3] < math.pi)  # elbow flexion
    elbow = arm.elbow(q)
    np.testing.assert_allclose(np.linalg.norm(elbow, axis=1), params.L1, atol=1e-9)
    # plausible elbow: off the shoulder-hand line towards down, back and out (-z, -x, -y)
    direction = np.asarray(hand) / np.linalg.norm(hand)
    off_axis = elbow - (elbow @ direction)[:, None] * direction
    preferred = np.array([-0.3, -0.3, -1.0])
    preferred -= (preferred @ direction) * direction
    assert np.mean(off_axis @ preferred) > 0.0
    if abs(direction[2]) < 0.9:
        assert np.mean(off_axis[:, 2]) < 0.0


def test_posture_samples_clip_unreachable_points_and_planar_branch():
    params = arm_params(1.75, 70.0)
    arm = Arm3D(params)
    far = np.array([1.5, 0.0, 0.0])
    q = sample_postures_3d(params, far, 10, np.random.default_rng(0))
    reach = np.linalg.norm(arm.fk(q), axis=1)
    assert np.all(reach < params.L1 + params.L2) and np.all(reach > params.L1 + params.L2 - 0.01)
    from ocr_nodes.core.arm2d import Arm2D
    arm2 = Arm2D(params)
    q2 = sample_postures_2d(params, (0.35, -0.30), 5, np.random.default_rng(0))
    np.testing.assert_allclose(arm2.fk(q2), np.tile([0.35, -0.30], (5, 1)), atol=1e-9)
    assert np.all(q2[:, 1] > 0.0)


# ---------------------------------------------------------------- demo data pieces
def test_mode_schedule_switches_to_a_different_mode():
    times, modes = mode_schedule(4, 60.0, (2.0, 3.0), np.random.default_rng(3))
    assert times[0] == 0.0 and np.all(np.diff(times) >= 2.0 - 1e-12)
    assert np.all(np.diff(times) <= 3.0 + 1e-12)
    assert np.all(modes[1:] != modes[:-1])
    assert set(modes[:4].tolist()) == {0, 1, 2, 3}


def test_body_points_and_world_frame_round_trip():
    from ocr_nodes.core.bodyframe import arm_points
    arm = Arm3D(arm_params(1.82, 80.0))
    q = np.array([[0.0, 0.0, 0.5 * math.pi, 0.1, 0, 0, 0, 0],
                  [0.3, -0.5, 1.0, 1.2, 0, 0, 0, 0]])
    pts = body_points(arm, q)
    rot, offset = world_transform(0.6, (1.6, -0.4, 1.45))
    world = {k: v @ rot.T + offset for k, v in pts.items()}
    back, frame = arm_points(world, side='r')
    assert frame.source == 'shoulders'
    np.testing.assert_allclose(back['hand'], arm.fk(q[:, :4]), atol=1e-12)
    np.testing.assert_allclose(back['elbow'], arm.elbow(q[:, :4]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(pts['r_hand'] - pts['r_elbow'], axis=1),
                               arm.params.L2, atol=1e-12)
