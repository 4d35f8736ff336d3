"""The state-known recognizer (recognition.oracle): its pieces and its run on the model's bag."""
import pathlib

import numpy as np
from ocr_nodes.core.files import bags
from ocr_nodes.core.recognition.offline import (align_labels, config_for_track,
                                                track_observations)
from ocr_nodes.core.recognition.oracle import (chain_step, library_posterior,
                                               state_known_run, tracked_states,
                                               TURNING_KEYS, turning_samples,
                                               turning_summary)
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
from ocr_nodes.core.sim.minjerk import (draw_scenario, PHASE_OUTWARD, scenario_track,
                                        shortened)
from ocr_nodes.core.tracking.ingest import ArmSample
import pytest

DEMO_7HZ = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_7hz'


def _sample(t, q):
    zero = np.zeros(3)
    return ArmSample(stamp=float(t), q=np.asarray(q, dtype=float), qd=np.zeros(4), hand=zero,
                     elbow=zero, upper_arm_length=0.3, forearm_length=0.3,
                     rotation=np.eye(3), shoulder=zero)


def test_tracked_states_are_centred_differences():
    # a motion linear in time: every difference, centred or one-sided, is its slope
    rng = np.random.default_rng(3)
    q0, v = rng.normal(size=4), rng.normal(size=4)
    times = np.cumsum(rng.uniform(0.02, 0.05, size=30))
    samples = [_sample(t, q0 + v * t) for t in times]
    samples[10] = None
    states = tracked_states(samples, window_s=0.13)
    assert np.all(np.isnan(states[10]))
    rows = np.r_[0:10, 11:30]
    np.testing.assert_allclose(states[rows, :4], q0 + v * times[rows, None], atol=1e-12)
    np.testing.assert_allclose(states[rows, 4:], np.tile(v, (rows.size, 1)), atol=1e-9)
    # on a parabola the centred difference is exact at the middle of its span
    a = rng.normal(size=4)
    times = np.arange(12) / 30.0
    states = tracked_states([_sample(t, a * t * t) for t in times], window_s=4 / 30.0)
    np.testing.assert_allclose(states[5, 4:], 2.0 * a * times[5], atol=1e-9)
    # one frame alone has no velocity
    assert np.all(np.isnan(tracked_states([_sample(0.0, q0)])))


def test_chain_step_is_the_prediction_of_the_forward_algorithm():
    rng = np.random.default_rng(4)
    alpha = rng.dirichlet(np.ones(5))
    matrix = rng.dirichlet(np.ones(5), size=5)
    matrix[2, 3] = 0.0
    matrix[2] /= matrix[2].sum()
    np.testing.assert_allclose(np.exp(chain_step(np.log(alpha), matrix)), alpha @ matrix,
                               rtol=1e-12)
    alpha[1:] = 0.0
    alpha[0] = 1.0
    with np.errstate(divide='ignore'):
        np.testing.assert_allclose(np.exp(chain_step(np.log(alpha), matrix)), matrix[0],
                                   rtol=1e-12)


def test_library_posterior_sums_the_families_of_a_mode():
    # filter modes 0..3 on their first family, then mode 0 and 2 on their second
    probs = np.random.default_rng(5).dirichlet(np.ones(6), size=3)
    out = library_posterior(probs, np.array([0, 1, 2, 3, 0, 2]), 4)
    np.testing.assert_allclose(out[:, 0], probs[:, 0] + probs[:, 4], rtol=1e-12)
    np.testing.assert_allclose(out[:, 2], probs[:, 2] + probs[:, 5], rtol=1e-12)
    np.testing.assert_allclose(out[:, [1, 3]], probs[:, [1, 3]], rtol=1e-12)
    np.testing.assert_allclose(out.sum(axis=1), 1.0, rtol=1e-12)


@pytest.mark.skipif(not DEMO_7HZ.exists(), reason='demo bag not built')
def test_state_known_recognizer_follows_the_models_own_bag():
    # the demo bag is made by the recognizer's own model (1.5 cm tracker noise): from the
    # tracked state its plans must name the mode nearly everywhere (94.8 / 95.7 % measured)
    library = load_library()
    track = bags.read_skeleton_bag(str(DEMO_7HZ))
    labels = bags.read_labels(str(DEMO_7HZ), body_id=track.body_id)
    runs = {rel: state_known_run(track, library, relative=rel) for rel in (False, True)}
    for run in runs.values():
        truth = align_labels(track.times, labels[0], labels[1], run.mode_names)
        ok = truth >= 0
        assert run.mode_names[-1] == 'rest' and run.probabilities.shape == (
            len(track.times), len(run.mode_names))
        np.testing.assert_allclose(run.probabilities.sum(axis=1), 1.0, atol=1e-9)
        assert np.mean(run.map_index[ok] == truth[ok]) > 0.9
        scored = ok & run.scored
        assert scored.sum() > 0.9 * ok.sum()
        assert np.mean(run.one_step_index[scored] == truth[scored]) > 0.8
        assert not run.scored[0] and np.all(run.one_step_index[~run.scored] == -1)
        # the model's hand of the IK state lies within the tracker's noise of the track
        assert 0.005 < np.nanmedian(run.offset_m) < 0.04
    assert not np.array_equal(runs[True].probabilities, runs[False].probabilities)
    # a recognizer that also observes the hand's velocity: the oracle scores the position by
    # the marginal of its noise, which is the position-only recognizer's noise
    config = config_for_track(RecognizerConfig(velocity_window_s=0.13),
                              track_observations(track))
    windowed = Recognizer(library, config)
    run = state_known_run(track, library, recognizer=windowed)
    np.testing.assert_allclose(run.probabilities, runs[False].probabilities, atol=1e-9)


def test_turning_of_a_straight_minimum_jerk_reach():
    # the track's side: a minimum-jerk reach is a straight line to its endpoint, so the
    # observed hand does not turn, speeds up in the first third and slows down in the last;
    # the plan's side: finite accelerations and durations from the recognizer's transition
    library = load_library()
    scenario = shortened(draw_scenario(library.targets, np.random.default_rng([15, 0])), 2)
    stream = scenario_track(scenario, 30.0, noise=False)
    movement = stream.phase == PHASE_OUTWARD
    samples = turning_samples(stream.track, library, stream.truth, movement)
    assert set(samples) == set(TURNING_KEYS)
    n = len(samples['position'])
    assert 20 < n <= int(movement.sum()) and all(len(v) == n for v in samples.values())
    assert max(samples['across_observed']) < 0.1
    first, _, last = turning_summary(samples)
    assert first['along_observed'] > 0.5 and last['along_observed'] < -0.5
    assert first['frames'] + _['frames'] + last['frames'] == n
    for key in ('along_plan', 'across_plan', 'plan_tf_s', 'remaining_s', 'heading_deg'):
        assert np.all(np.isfinite(samples[key]))
    assert min(samples['plan_tf_s']) > 0.0 and min(samples['remaining_s']) >= 0.0
    # the endpoints lie 1-8 cm off the targets: early on the hand heads nearly at its target
    assert first['heading_deg'] < 20.0
