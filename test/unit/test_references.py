"""
Tests of the kinematic references of the held-out evaluation (issue #15).

The minimum-jerk path reference is checked on the data of its own model (noise-free
minimum-jerk streams, where it must be right from the second outward frame on) and the
onset ceiling on labels whose counts are known.
"""
import numpy as np
from ocr_nodes.core.recognition.baseline import nearest_target_map
from ocr_nodes.core.recognition.metrics import evaluation_scores
from ocr_nodes.core.recognition.offline import track_observations
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.recognition.references import minjerk_path, onset_ceiling, onsets
from ocr_nodes.core.sim.minjerk import (draw_scenario, min_jerk, PHASE_HOLD, PHASE_OUTWARD,
                                        PHASE_REST, PHASE_RETURN, REST_LABEL, scenario_track)
import pytest


def test_onset_ceiling_counts_the_frames_after_each_onset():
    # 10 Hz: rest 4, outward 5 (the hand 1 cm a frame along x), hold 3, return 3; twice
    phase = np.array(([PHASE_REST] * 4 + [PHASE_OUTWARD] * 5 + [PHASE_HOLD] * 3
                      + [PHASE_RETURN] * 3) * 2)
    truth = np.where((phase == PHASE_OUTWARD) | (phase == PHASE_HOLD), 0, REST_LABEL)
    times = np.arange(phase.size) / 10.0
    hand = np.zeros((phase.size, 3))
    for start in (4, 19):
        hand[start:start + 5, 0] = 0.01 * np.arange(5)
    out = onset_ceiling(times, truth, phase, hand, windows=(0.1, 0.3))
    # 16 library-mode frames; w = 0.1 s: the onset frames (2), w = 0.3 s: 3 frames each
    assert out['0.1'] == {'share': 2 / 16, 'ceiling': 14 / 16, 'travel_m_median': 0.0}
    assert out['0.3']['share'] == pytest.approx(6 / 16)
    assert out['0.3']['travel_m_median'] == pytest.approx(0.01)


def test_onsets_start_each_movement_at_its_first_observed_frame():
    phase = np.array([PHASE_REST, PHASE_OUTWARD, PHASE_OUTWARD, PHASE_HOLD, PHASE_OUTWARD,
                      PHASE_OUTWARD, PHASE_OUTWARD])
    np.testing.assert_array_equal(onsets(phase), [-1, 1, 1, -1, 4, 4, 4])
    seen = np.array([True, True, True, True, False, True, True])
    np.testing.assert_array_equal(onsets(phase, seen), [-1, 1, 1, -1, -1, 5, 5])


def test_minjerk_path_names_the_goal_of_its_own_models_reaches():
    library = load_library()
    scenario = draw_scenario(library.targets, np.random.default_rng([15, 0]))
    stream = scenario_track(scenario, 30.0, noise=False)
    obs = track_observations(stream.track)
    hand = np.asarray(obs.hand, dtype=float)
    base = nearest_target_map(obs.times, hand, library.targets, with_rest=True)
    path = minjerk_path(obs.times, hand, library.targets, stream.phase, base)
    outward = stream.phase == PHASE_OUTWARD
    first = outward & ~np.r_[False, outward[:-1]]         # each movement's onset frame
    np.testing.assert_array_equal(path[~outward | first], base[~outward | first])
    scores = evaluation_scores(path, stream.truth, obs.times, movement=outward)
    right, frames = scores['outward_right'], scores['outward_frames']
    # from the second outward frame (33 ms in) on, every reach is named (its endpoint lies
    # 1-8 cm from the target, the other targets are 30 cm and more away)
    assert frames[1] > 0 and right[1:] == frames[1:]
    assert scores['movement_accuracy'] > 0.95


def test_minjerk_path_templates_are_the_generators_paths():
    # a rest-to-rest path to goal 1 at T = 0.8 s, sampled at 30 Hz from its onset: the
    # templates hold sim.minjerk.min_jerk's formula, so goal 1 fits at every frame
    goals = np.array([[0.4, -0.2, 0.0], [0.3, 0.3, 0.2], [0.0, 0.4, -0.3]])
    start = np.array([0.0, -0.1, -0.5])
    t = np.arange(25) / 30.0
    hand, _, _ = min_jerk(start, goals[1], 0.8, t)
    phase = np.full(t.size, PHASE_OUTWARD)
    out = minjerk_path(t, hand, goals, phase, np.zeros(t.size, dtype=int),
                       durations_s=(0.5, 0.8, 1.1))
    np.testing.assert_array_equal(out[1:], 1)
