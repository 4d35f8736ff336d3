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
