"""FrameGate: every kind of bad tracker input is rejected or cleaned, and counted."""
import math

import numpy as np

from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig

NAMES = ['r_shoulder', 'r_elbow', 'r_hand', 'l_shoulder']
POS = [(0.0, 0.0, 1.4), (0.0, -0.3, 1.2), (0.2, -0.3, 1.0), (0.0, 0.35, 1.4)]


def test_clean_frame_passes_unchanged():
    gate = FrameGate()
    frame, why = gate.accept('0', 1.0, 'world', NAMES, POS, [1.0, 0.9, 0.8, 0.7])
    assert why is None
    assert frame.has('r_shoulder', 'r_elbow', 'r_hand', 'l_shoulder')
    np.testing.assert_array_equal(frame.point('r_hand'), POS[2])
    assert frame.confidences['l_shoulder'] == 0.7
    assert gate.counts['accepted'] == 1 and gate.counts['rejected'] == 0


def test_rejections_and_counts():
    gate = FrameGate(GateConfig(min_interval_s=0.001))
    assert gate.accept('0', 1.0, 'w', NAMES, POS[:3])[1] == 'malformed'
    assert gate.accept('0', 1.0, 'w', NAMES, POS, [1.0])[1] == 'malformed'
    assert gate.accept('0', 1.0, 'w', [], [])[1] == 'empty'
    assert gate.accept('0', math.nan, 'w', NAMES, POS)[1] == 'bad_stamp'
    bad = list(POS)
    bad[2] = (math.nan, 0.0, 0.0)
    assert gate.accept('0', 1.0, 'w', NAMES, bad)[1] == 'missing_joint'
    bad[2] = (1e9, 0.0, 0.0)
    assert gate.accept('0', 1.0, 'w', NAMES, bad)[1] == 'missing_joint'
    assert gate.accept('0', 1.0, 'w', NAMES, POS, [1, 1, -0.5, 1])[1] == 'missing_joint'
    assert gate.accept('0', 1.0, 'w', NAMES, POS, [1, 1, 1.5, 1])[1] == 'missing_joint'
    assert gate.accept('0', 2.0, 'w', NAMES, POS)[1] is None
    assert gate.accept('0', 2.0, 'w', NAMES, POS)[1] == 'stale_stamp'        # duplicate
    assert gate.accept('0', 1.5, 'w', NAMES, POS)[1] == 'stale_stamp'        # backwards
    assert gate.accept('0', 2.0002, 'w', NAMES, POS)[1] == 'burst'
    assert gate.accept('1', 1.0, 'w', NAMES, POS)[1] is None                 # other body
    c = gate.counts
    assert (c['malformed'], c['empty'], c['bad_stamp'], c['missing_joint']) == (2, 1, 1, 4)
    assert (c['nonfinite_joint'], c['implausible_joint'], c['bad_confidence']) == (1, 1, 2)
    assert (c['stale_stamp'], c['burst'], c['accepted']) == (2, 1, 2)
    assert c['rejected'] == 11


def test_optional_joints_are_dropped_not_the_frame():
    gate = FrameGate()
    pos = list(POS)
    pos[3] = (math.inf, 0.0, 0.0)
    frame, why = gate.accept('0', 1.0, 'w', NAMES + ['r_tail'], pos + [(0, 0, 0)])
    assert why is None
    assert not frame.has('l_shoulder') and frame.has('r_tail')
    assert gate.counts['unknown_joint'] == 1 and gate.counts['nonfinite_joint'] == 1
    gate.forget('0')
    assert gate.accept('0', 0.5, 'w', NAMES, POS)[1] is None     # forgotten body restarts


def test_marker_grouping_and_joint_map():
    from ocr_nodes.core.tracking.skeleton import group_markers, parse_joint_map
    jm = parse_joint_map([])
    assert jm[12] == 'r_shoulder' and jm[15] == 'r_hand' and jm[5] == 'l_shoulder'
    assert parse_joint_map(['3:r_hand', '4: r_elbow']) == {3: 'r_hand', 4: 'r_elbow'}
    for bad in (['r_hand'], ['x:r_hand'], ['3:']):
        try:
            parse_joint_map(bad)
        except ValueError as exc:
            assert repr(bad[0]) in str(exc)
        else:
            raise AssertionError(f'{bad} accepted')
    markers = [(112, 1.0, 'cam', (1, 2, 3)), (115, 1.1, 'cam', (4, 5, 6)),
               (212, 1.0, 'cam', (7, 8, 9)), (199, 1.0, 'cam', (0, 0, 0))]
    out = group_markers(markers, jm)
    assert out == [('1', 1.1, 'cam', ['r_shoulder', 'r_hand'], [(1, 2, 3), (4, 5, 6)]),
                   ('2', 1.0, 'cam', ['r_shoulder'], [(7, 8, 9)])]


def _stream(gate, stamps, body='0'):
    """Feed clean frames at ``stamps``; return [(reason, restarted)] per frame."""
    out = []
    for t in stamps:
        frame, why = gate.accept(body, t, 'w', NAMES, POS)
        out.append((why, frame.restarted if frame is not None else None))
    return out


def test_a_frame_far_ahead_is_rejected_and_leaves_the_clock_alone():
    # one frame stamped in 2038 used to move the body's clock there: every later frame
    # was stale until the body timed out
    gate = FrameGate()
    t = 1.7e9 + np.arange(10) / 30
    out = _stream(gate, list(t[:5]) + [2.15e9] + list(t[5:]))
    assert out[5] == ('clock_jump', None)
    assert [r for r, _ in out[:5] + out[6:]] == [None] * 10
    assert not any(restarted for _, restarted in out[:5] + out[6:])
    assert gate.counts['clock_jump'] == 1 and gate.counts['restarts'] == 0
    assert gate.last_stamp['0'] == t[-1]


def test_a_frame_far_behind_is_rejected_once_and_the_stream_goes_on():
    gate = FrameGate()
    t = list(100.0 + np.arange(8) / 30)
    out = _stream(gate, t[:4] + [3.0] + t[4:])
    assert [r for r, _ in out] == [None] * 4 + ['clock_jump'] + [None] * 4
    assert gate.counts['restarts'] == 0


def test_a_looped_bag_restarts_the_body_after_a_few_frames():
    # bag_player --loop: the stamps start again from the bag's first; the third frame that
    # follows the new clock restarts the body instead of rejecting it for seconds
    gate = FrameGate()
    first = list(100.0 + np.arange(60) / 30)        # 2 s of stream
    out = _stream(gate, first + first[:10])
    loop = out[60:]
    assert [r for r, _ in loop[:2]] == ['stale_stamp', 'stale_stamp']
    assert loop[2] == (None, True)
    assert [r for r, _ in loop[3:]] == [None] * 7 and not any(x for _, x in loop[3:])
    assert gate.counts['restarts'] == 1 and gate.last_stamp['0'] == first[9]


def test_a_frame_slightly_ahead_costs_the_body_a_restart_not_its_stream():
    # a frame 2 s ahead (within max_clock_jump_s) is accepted; the frames after it are off
    # the clock and follow each other, so after restart_frames the body goes on
    gate = FrameGate()
    t = list(50.0 + np.arange(12) / 20)
    out = _stream(gate, t[:4] + [t[3] + 2.0] + t[4:])
    assert out[4] == (None, False)
    assert [r for r, _ in out[5:7]] == ['stale_stamp', 'stale_stamp']
    assert out[7] == (None, True)
    assert [r for r, _ in out[8:]] == [None] * 5


def test_duplicates_and_junk_between_clean_frames_never_restart():
    # what the node fuzz test interleaves: a frame 3 s back, a duplicate, a burst
    gate = FrameGate(GateConfig(min_interval_s=0.01))
    t = 10.0
    for k in range(20):
        t += 1 / 7
        assert _stream(gate, [t]) == [(None, False)]
        _stream(gate, [t - 3.0, t, t + 0.002, t + 0.004])
    assert gate.counts['restarts'] == 0 and gate.counts['accepted'] == 20


def test_the_bound_on_bodies_refuses_new_ones_until_one_is_forgotten():
    gate = FrameGate(GateConfig(max_bodies=2))
    assert _stream(gate, [1.0], 'a') == [(None, False)]
    assert _stream(gate, [1.0], 'b') == [(None, False)]
    assert _stream(gate, [1.0], 'c') == [('too_many_bodies', None)]
    assert gate.bodies == ['a', 'b']
    gate.forget('a')
    assert _stream(gate, [1.1], 'c') == [(None, False)]
    assert gate.counts['too_many_bodies'] == 1


def test_every_frame_is_counted_once_and_per_body_in_the_period():
    gate = FrameGate(GateConfig(max_bodies=1))
    _stream(gate, [1.0, 1.1, 1.1, 1.2], 'a')            # one duplicate
    gate.accept('a', 1.3, 'w', NAMES, POS[:2])             # malformed
    _stream(gate, [1.0], 'x')                              # refused body
    gate.accept('y', 1.0, 'w', [], [])                     # empty, unknown body
    bodies, total = gate.take_period()
    c = gate.counts
    assert c['frames'] == 7 == c['accepted'] + c['rejected']
    assert total['frames'] == 7 and total['rejected'] == 4
    assert set(bodies) == {'a'}
    assert (bodies['a']['frames'], bodies['a']['accepted'], bodies['a']['rejected']) == (5, 3, 2)
    assert bodies['a']['stale_stamp'] == 1 and bodies['a']['malformed'] == 1
    bodies, total = gate.take_period()
    assert bodies['a']['frames'] == 0 and total['frames'] == 0


def test_prediction_only_steps_advance_the_clock_only_forward():
    gate = FrameGate(GateConfig(min_interval_s=0.01))
    _stream(gate, [5.0])
    assert not gate.admits('0', 5.0) and not gate.admits('0', 4.0)
    assert not gate.admits('0', 5.005) and not gate.admits('0', 60.0)
    assert not gate.admits('other', 6.0)
    assert gate.advance('0', 5.1) and gate.last_stamp['0'] == 5.1
    assert not gate.advance('0', 5.05) and gate.last_stamp['0'] == 5.1


def test_gate_config_refuses_values_it_cannot_work_with():
    import pytest
    for field, value in (('max_bodies', 0), ('restart_frames', 1), ('min_confidence', 1.5),
                         ('max_clock_jump_s', 0.0), ('min_interval_s', -1.0)):
        with pytest.raises(ValueError, match=field):
            GateConfig(**{field: value})
