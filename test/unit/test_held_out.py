"""
Tests of the held-out evaluation of the recognizer (issue #15).

The nearest-target baseline, the evaluation metrics, the real-clip streams and
``ocr report-recognition --generator / --real``.
"""
import json
import pathlib

import numpy as np
from ocr_nodes.cli import main as cli_main
from ocr_nodes.commands.report_recognition import GENERATOR_SEED, QUICK_REACHES
from ocr_nodes.core.recognition.baseline import (BaselineConfig, hand_velocity,
                                                 nearest_target_map)
from ocr_nodes.core.recognition.evaluation import (clip_labels, generator_streams,
                                                   real_groups, real_streams, rest_index_of,
                                                   REST_MODE)
from ocr_nodes.core.recognition.metrics import (evaluation_scores, masked_accuracy,
                                                mean_log_probability, onset_latencies,
                                                spread)
from ocr_nodes.core.recognition.offline import track_observations
from ocr_nodes.core.recognition.oracle import state_known_run
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.sim.minjerk import (PHASE_HOLD, PHASE_OUTWARD, PHASE_REST, PHASE_RETURN,
                                        REST_LABEL)
import pytest

REAL = pathlib.Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data' / 'mocap' / \
    'smartbody'
needs_real = pytest.mark.skipif(not (REAL / 'segments.json').is_file(),
                                reason='../shared/data/mocap/smartbody is absent')


# ---------------------------------------------------------------- baseline
def test_hand_velocity_is_the_slope_of_a_straight_line():
    t = np.arange(10) / 30.0
    hand = np.array([0.1, 0.0, -0.5]) + t[:, None] * np.array([0.6, -0.3, 0.9])
    hand[4] = np.nan
    v = hand_velocity(t, hand, 0.15)
    np.testing.assert_allclose(v[[1, 2, 3, 5, 6, 9]], [[0.6, -0.3, 0.9]] * 6, atol=1e-12)
    np.testing.assert_array_equal(v[0], 0.0)           # one frame: no velocity
    assert np.all(np.isnan(v[4]))


def test_baseline_picks_the_target_the_hand_heads_for():
    targets = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.5, 0.0]])
    t = np.arange(8) / 30.0
    # at x = 0.2 m: nearer A (0.2 m) than B (0.3 m) standing still ...
    still = np.tile([0.2, 0.0, 0.0], (8, 1))
    np.testing.assert_array_equal(nearest_target_map(t, still, targets), 0)
    # ... but moving at 1 m/s towards B (x_k = 0.2 - (7 - k) / 30, ending at 0.2): frame 3
    # is at 0.067 m from A, and 0.4 s on 0.033 m from B; frame 2 is 0.033 from A, 0.067 from B
    moving = np.array([0.2, 0.0, 0.0]) + (t - t[-1])[:, None] * np.array([1.0, 0.0, 0.0])
    out = nearest_target_map(t, moving, targets)
    np.testing.assert_array_equal(out, [0, 0, 0, 1, 1, 1, 1, 1])
    # heading to C at 0.3 m/s: extrapolated 0.4 s it is 0.38 m from C, 0.47 from B
    slow = np.array([0.1, 0.1, 0.0]) + (t - t[-1])[:, None] * np.array([0.0, 0.3, 0.0])
    assert nearest_target_map(t, slow, targets)[-1] == 0     # still nearest A
    short = BaselineConfig(horizon_s=0.0)
    np.testing.assert_array_equal(nearest_target_map(t, moving, targets, short), 0)
    # a missing frame repeats the previous answer; none before the first observation: 0
    gap = moving.copy()
    gap[[0, 5]] = np.nan
    out = nearest_target_map(t, gap, targets)
    assert out[0] == 0 and out[5] == out[4] == 1 and out[6] == 1


def test_baseline_rest_rule():
    targets = np.array([[0.4, 0.2, 0.2], [0.4, -0.2, 0.2]])
    t = np.arange(40) / 30.0
    rest = np.array([0.05, -0.02, -0.6])
    hand = np.tile(rest, (40, 1)) + 1e-3 * np.sin(np.arange(40))[:, None]
    hand[20:] += (t[20:] - t[20])[:, None] * np.array([0.0, 0.0, 1.0])    # leaves at 1 m/s
    out = nearest_target_map(t, hand, targets, with_rest=True)
    assert np.all(out[:20] == 2)                        # slow and at rest
    assert np.all(out[22:] < 2)                         # fast (and soon far): a target
    assert np.all(nearest_target_map(t, hand, targets) < 2)
    far = hand.copy()
    far[:] = [0.4, 0.2, 0.2]                            # slow, but its start is not rest ...
    far[:10] = rest
    out = nearest_target_map(t, far, targets, with_rest=True)
    assert np.all(out[:10] == 2) and np.all(out[15:] == 0)


# ---------------------------------------------------------------- metrics
def test_masked_accuracy_and_spread():
    assert masked_accuracy([0, 1, 1, 2], [0, 1, 2, 2], [True, True, True, False]) == \
        pytest.approx(2 / 3)
    assert np.isnan(masked_accuracy([0], [0], [False]))
    assert spread([0.7, 0.9, np.nan, 0.8]) == pytest.approx(0.2)
    assert np.isnan(spread([np.nan]))


def test_onset_latency_is_the_first_three_frame_run():
    truth = np.array([-1, -1, 0, 0, 0, 0, 0, -1, -1, 1, 1, 1, 1, 2, 2])
    pred = np.array([3, 3, 3, 0, 3, 0, 0, 0, 3, 3, 1, 1, 1, 2, 2])
    t = np.arange(truth.size) * 0.1
    # mode 0 from frame 2: runs of 0 at 3 (one frame), 5-7 -> 5-6 only inside: 0..6 has
    # [5, 6] = 2 frames: undetected. mode 1 from 9: run 10-12 -> 0.1 s. mode 2 from 13: two
    # frames left in the stream: undetected
    lat = onset_latencies(pred, truth, t)
    assert lat.size == 3
    assert np.isnan(lat[0]) and lat[1] == pytest.approx(0.1) and np.isnan(lat[2])
    pred[4] = 0                                   # now 3..6 is a run: from frame 3
    lat = onset_latencies(pred, truth, t, run_frames=3)
    assert lat[0] == pytest.approx(0.1)
    assert onset_latencies(pred, truth, t, run_frames=2)[2] == pytest.approx(0.0)
    assert onset_latencies([0, 0, 0], [0, 0, 0], [0, 1, 2]).size == 0   # no switch


def test_mean_log_probability_of_the_true_mode():
    p = np.array([[0.5, 0.5, 0.0], [0.25, 0.75, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    truth = np.array([0, 1, -1, 1])
    expected = (np.log(0.5) + np.log(0.75) + np.log(1e-12)) / 3
    assert mean_log_probability(p, truth) == pytest.approx(expected)
    assert np.isnan(mean_log_probability(p, [-1] * 4))


def test_evaluation_scores_with_and_without_a_rest_mode():
    truth = np.array([-1, -1, 0, 0, 0, 0, -1, -1])
    phase = np.array([PHASE_REST, PHASE_REST, PHASE_OUTWARD, PHASE_OUTWARD, PHASE_HOLD,
                      PHASE_HOLD, PHASE_RETURN, PHASE_REST])
    t = np.arange(8) / 10.0
    pred = np.array([2, 1, 1, 0, 0, 0, 2, 2])               # 2 = rest (K = 2)
    rejected = np.array([1, 0, 1, 0, 0, 0, 1, 0], dtype=bool)
    sc = evaluation_scores(pred, truth, t, movement=phase == PHASE_OUTWARD,
                           settled=phase == PHASE_HOLD, rest_index=2, rejected=rejected,
                           reinitialised=np.zeros(8, dtype=bool))
    assert sc['accuracy'] == pytest.approx(0.75)
    assert sc['movement_accuracy'] == pytest.approx(0.5)
    assert sc['settled_accuracy'] == pytest.approx(1.0)
    assert sc['rest_accuracy'] == pytest.approx(0.75)
    assert sc['all_accuracy'] == pytest.approx(6 / 8)
    assert sc['latency_s'] == [pytest.approx(0.1)] and sc['undetected_onsets'] == 0
    assert sc['rest_rejected'] == 2 and sc['rest_reinitialised'] == 0
    assert sc['mean_log_p_true'] is None
    # outward frames 2, 3: position 0 wrong (1 for 0), position 1 right
    assert sc['outward_right'][:3] == [0, 1, 0] and sc['outward_frames'][:3] == [1, 1, 0]
    plain = evaluation_scores(pred, truth, t)
    assert plain['rest_accuracy'] is None and plain['all_accuracy'] is None
    assert plain['movement_accuracy'] is None and plain['rest_rejected'] is None
    assert plain['outward_frames'] is None


def test_outward_positions_count_each_movement_from_its_onset():
    """Two movements (one straight after the other's mode), positions past the cap dropped."""
    from ocr_nodes.core.recognition.metrics import outward_positions
    truth = np.array([-1, 0, 0, 0, 1, 1, -1, 2, 2, 2, 2])
    moving = np.array([0, 1, 1, 1, 1, 1, 0, 1, 1, 1, 1], dtype=bool)
    pred = np.array([0, 3, 0, 0, 1, 0, 0, 2, 2, 2, 2])
    right, total = outward_positions(pred, truth, moving, positions=3)
    # runs: mode 0 at frames 1-3, mode 1 at 4-5, mode 2 at 7-10 (frame 10 past the cap)
    assert total == [3, 3, 2] and right == [2, 2, 2]


def test_rest_mode_is_recognised_only_after_the_library():
    library = load_library()
    names = library.mode_names
    assert rest_index_of(names, library) is None
    assert rest_index_of(names + (REST_MODE,), library) == library.n_modes
    assert rest_index_of((REST_MODE,) + names, library) is None


# ---------------------------------------------------------------- streams
def test_clip_labels_and_groups():
    seg = {'outward_start_frame': 3, 'outward_end_frame': 6, 'hold_end_frame': 8,
           'return_end_frame': 10}
    truth, phase = clip_labels(12, seg)
    np.testing.assert_array_equal(truth, [-1, -1, -1, 0, 0, 0, 0, 0, -1, -1, -1, -1])
    np.testing.assert_array_equal(phase, [0, 0, 0, 1, 1, 1, 2, 2, 3, 3, 3, 0])
    names = ['c%02d' % i for i in range(25)]
    groups = real_groups(names, 4)
    assert len(groups) == 7 and all(len(set(g)) == 4 for g in groups)
    assert set(sum(groups, [])) == set(names)


def test_generator_streams_share_the_scenario_across_rates():
    library = load_library()
    streams = generator_streams(library, [7.0, 30.0], 1, 0, reaches=2)
    assert [s.rate_hz for s in streams] == [7.0, 30.0]
    a, b = streams
    assert a.name == b.name and b.truth.size > 4 * a.truth.size - 8
    assert set(np.unique(b.truth)) <= set(range(library.n_modes)) | {REST_LABEL}
    assert np.all((b.truth >= 0) == np.isin(b.phase, (PHASE_OUTWARD, PHASE_HOLD)))


@needs_real
def test_real_streams_follow_the_annotations():
    library = load_library()
    segments = {e['clip']: e for e in json.loads((REAL / 'segments.json').read_text())}
    streams = real_streams(REAL, library, rates=(30.0, 7.0), groups=2)
    assert len(streams) == 4 and [s.rate_hz for s in streams] == [30.0, 7.5, 30.0, 7.5]
    s30, s7 = streams[:2]
    clips = [name + '.csv' for name in s30.library.mode_names]
    assert len(set(clips)) == 4
    start = 0
    for mode, clip in enumerate(clips):
        seg = segments[clip]
        k = np.arange(seg['frames'])
        inside = (k >= seg['outward_start_frame']) & (k < seg['hold_end_frame'])
        np.testing.assert_array_equal(s30.truth[start:start + seg['frames']],
                                      np.where(inside, mode, REST_LABEL))
        # the target: where the hand holds, in the recognizer's body frame (the shoulder line
        # turns; segments.json's endpoint is in the rest pose's frame)
        held = track_observations(s30.track).hand[start + seg['outward_end_frame']:
                                                  start + seg['hold_end_frame'] + 1]
        np.testing.assert_allclose(s30.library.targets[mode], np.median(held, axis=0),
                                   atol=1e-12)
        assert np.linalg.norm(s30.library.targets[mode] - seg['hand_endpoint_body_m']) < 0.25
        shoulder = s30.track.joint('r_shoulder')
        np.testing.assert_allclose(shoulder[start], shoulder[0], atol=1e-12)
        start += seg['frames']
    assert start == s30.truth.size
    np.testing.assert_array_equal(s7.truth, s30.truth[::4])
    np.testing.assert_allclose(np.diff(s7.track.times), 4 / 30.0)
    assert np.all(s30.library.position_weights == library.position_weights[0])
    obs = track_observations(s30.track)
    assert np.all(np.isfinite(obs.hand))


# ---------------------------------------------------------------- the command
def _report(tmp_path, capsys, extra):
    rc = cli_main(['report-recognition', '--quick', '--json', '--out', str(tmp_path)] + extra)
    out = capsys.readouterr().out
    assert rc == 0
    return json.loads(out)


def test_report_command_on_a_quick_generator_stream(tmp_path, capsys):
    report = _report(tmp_path, capsys, ['--generator', '--rates', '30', '--state-known'])
    assert report['particles'] == 30 and report['seeds'] == [0, 1]
    (row,) = report['streams']
    assert row['rate_hz'] == 30.0 and row['source'] == 'generator'
    rec, base = row['recognizer'], row['baseline']
    assert len(rec['per_seed']) == 2
    accs = [s['accuracy'] for s in rec['per_seed']]
    assert rec['accuracy'] == pytest.approx(np.mean(accs))
    assert rec['accuracy_spread'] == pytest.approx(max(accs) - min(accs))
    assert rec['mean_log_p_true'] <= 0.0
    # the baseline's figures are those of the baseline on the same stream
    library = load_library()
    (stream,) = generator_streams(library, [30.0], 1, GENERATOR_SEED, reaches=QUICK_REACHES)
    obs = track_observations(stream.track)
    base_map = nearest_target_map(obs.times, obs.hand, library.targets,
                                  with_rest=row['rest_mode'])
    assert base['accuracy'] == pytest.approx(masked_accuracy(base_map, stream.truth,
                                                             stream.truth >= 0))
    assert base['frames'] == row['frames'] == stream.truth.size
    assert report['summary']['generator']['30']['baseline']['accuracy'] == base['accuracy']
    text = (tmp_path / 'held_out_report.md').read_text()
    assert 'recognizer' in text and 'baseline' in text
    # the by-position counts pool: the seeds' sum in the row, the row's in the summary
    assert rec['outward_frames'] == list(np.sum([s['outward_frames'] for s in rec['per_seed']],
                                                axis=0))
    pooled = report['summary']['generator']['30']['recognizer']
    assert pooled['outward_right'] == rec['outward_right'] and sum(rec['outward_frames']) > 0
    assert '## Outward frames by position' in text
    # the state-known recognizer: its scores are those of its run on the same stream
    run = state_known_run(stream.track, stream.library)
    known = row['state_known']
    assert report['state_known'] and known['accuracy'] == pytest.approx(masked_accuracy(
        run.map_index, stream.truth, stream.truth >= 0))
    assert 0.0 <= known['one_step_accuracy'] <= 1.0
    parts = report['summary']['generator']['30']['state_known']['turning']
    assert len(parts) == 3 and sum(p['frames'] for p in parts) == len(
        known['turning']['position']) > 0
    assert '## Turning' in text
    assert report['summary']['generator']['30']['state_known']['accuracy'] == known['accuracy']
    assert '| state-known |' in text and '## State-known one-step predictions' in text
    assert cli_main(['report-recognition', '--state-known', '--out', str(tmp_path)]) == 2
    assert cli_main(['report-recognition', '--generator', '--seeds', '0',
                     '--out', str(tmp_path)]) == 2
    assert cli_main(['report-recognition', '--real', str(tmp_path / 'nope'),
                     '--out', str(tmp_path)]) == 2


@needs_real
def test_report_command_on_a_quick_real_stream(tmp_path, capsys):
    report = _report(tmp_path, capsys, ['--real', str(REAL), '--rates', '7.5',
                                        '--references'])
    (row,) = report['streams']
    assert row['rate_hz'] == 7.5 and row['source'] == 'real'
    assert row['modes'][:4] == row['name'].split('(')[1][:-1].split(', ')
    assert 0.0 <= row['baseline']['accuracy'] <= 1.0
    assert row['recognizer']['onsets'] == 4
    # the path reference is the baseline off outward frames: the same hold frames
    path, base = row['minjerk_path'], row['baseline']
    assert report['references'] and path['settled_accuracy'] == base['settled_accuracy']
    assert path['rest_accuracy'] == base['rest_accuracy']
    ceiling = report['summary']['real']['7.5']['onset_ceiling']
    # at 7.5 Hz the onset frame is the only one within 0.1 s: 4 of the mode frames
    assert ceiling['0.1']['share'] == pytest.approx(4 / row['baseline']['mode_frames'])
    assert ceiling['0.1']['travel_m_median'] == 0.0
    text = (tmp_path / 'held_out_report.md').read_text()
    assert '## Onset ceiling' in text and '| minjerk-path |' in text
    assert cli_main(['report-recognition', '--references', '--out', str(tmp_path)]) == 2
