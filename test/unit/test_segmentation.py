"""
Movement segmentation on the hand speed, against closed forms of minimum-jerk motion.

A minimum-jerk movement (Flash & Hogan 1985) from a to b in T seconds,
x(tau) = a + (b - a)(10 tau^3 - 15 tau^4 + 6 tau^5), has the speed profile
|b - a| / T * 30 tau^2 (1 - tau)^2, whose peak is at tau = 1/2 and which crosses 5 % of the
peak at tau (1 - tau) = sqrt(0.05) / 4: tau = 0.0593 and 0.9407.
"""
import math
import pathlib

import numpy as np
from ocr_nodes.core.tracking.segmentation import find_movements, SegmentationConfig
import pytest

TAU_5 = 0.5 - math.sqrt(0.25 - math.sqrt(0.05) / 4.0)
REST = np.array([0.02, -0.05, -0.55])
TARGET = np.array([0.40, -0.15, -0.10])


def min_jerk(t, t0, duration, a, b):
    """Minimum-jerk path from a (before t0) to b (after t0 + duration)."""
    tau = np.clip((np.asarray(t) - t0) / duration, 0.0, 1.0)[:, None]
    return a + (b - a) * (10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5)


def reach_and_return(rate, reach_s=0.9, hold_s=0.5, back_s=1.1, rest_s=0.6):
    """Rest, reach to TARGET, hold, return to REST, rest; frame times and hand path."""
    t = np.arange(0.0, rest_s + reach_s + hold_s + back_s + rest_s, 1.0 / rate)
    out = min_jerk(t, rest_s, reach_s, REST, TARGET)
    back = min_jerk(t, rest_s + reach_s + hold_s, back_s, TARGET, REST) - TARGET
    return t, out + back


@pytest.mark.parametrize('rate', [7.0, 30.0, 120.0])
def test_onset_and_end_of_a_reach_and_its_return(rate):
    t, hand = reach_and_return(rate)
    moves = find_movements(t, hand)
    assert [m.kind for m in moves] == ['outward', 'return']
    reach, back = moves
    frame = 1.0 / rate
    # the 5 % crossings of the closed form, to a frame (the first frame at or above 5 %)
    assert reach.start_s == pytest.approx(0.6 + TAU_5 * 0.9, abs=frame + 1e-9)
    assert reach.end_s == pytest.approx(0.6 + (1 - TAU_5) * 0.9, abs=frame + 1e-9)
    assert back.start_s == pytest.approx(2.0 + TAU_5 * 1.1, abs=frame + 1e-9)
    assert reach.peak_speed_mps == pytest.approx(
        np.linalg.norm(TARGET - REST) / 0.9 * 1.875, rel=0.05 if rate > 10 else 0.2)
    assert reach.amplitude_m == pytest.approx(np.linalg.norm(TARGET - REST), rel=0.02)
    assert reach.ended_by == 'speed' and reach.end_index < back.start_index


@pytest.mark.parametrize('rate,noise', [(30.0, 0.01), (120.0, 0.01), (30.0, 0.02)])
def test_tracker_noise_moves_the_segment_little(rate, noise):
    rng = np.random.default_rng(3)
    t, hand = reach_and_return(rate)
    errors = []
    for _ in range(5):
        moves = find_movements(t, hand + noise * rng.standard_normal(hand.shape))
        outward = [m for m in moves if m.kind == 'outward']
        assert len(outward) == 1, moves
        errors.append((outward[0].start_s - (0.6 + TAU_5 * 0.9),
                       outward[0].end_s - (0.6 + (1 - TAU_5) * 0.9)))
    # the onset moves by a few hundredths of a second, the end by about as much
    assert np.max(np.abs(errors)) < 0.12, errors


def test_a_reach_flowing_into_its_return_ends_at_the_turning_point():
    rate = 30.0
    t = np.arange(0.0, 3.0, 1.0 / rate)
    hand = min_jerk(t, 0.5, 0.8, REST, TARGET) + min_jerk(t, 1.1, 0.9, TARGET, REST) - TARGET
    moves = find_movements(t, hand)
    assert [m.kind for m in moves] == ['outward', 'return']
    reach = moves[0]
    assert reach.ended_by == 'turn'
    far = np.argmax(np.linalg.norm(hand - hand[reach.start_index], axis=1))
    assert abs(reach.end_index - far) <= 1


def test_a_punch_ends_at_full_extension_while_still_fast():
    rate = 30.0
    t = np.arange(0.0, 2.0, 1.0 / rate)
    guard, extended = np.array([0.15, 0.0, 0.05]), np.array([0.62, 0.0, 0.02])
    # a jab that would overshoot 8 cm past full extension if the arm did not stop it
    overshoot = min_jerk(t, 0.5, 0.3, guard, extended + [0.08, 0.0, 0.0])
    reach = np.linalg.norm(extended)
    dist = np.linalg.norm(overshoot, axis=1)
    hand = np.where((dist > reach)[:, None], overshoot / dist[:, None] * reach, overshoot)
    hand += min_jerk(t, 0.9, 0.4, np.zeros(3), guard - hand[-1])
    moves = find_movements(t, hand, action='punch')
    strike = moves[0]
    assert strike.kind == 'outward' and strike.ended_by == 'extension'
    first_extended = np.flatnonzero(dist > reach)[0]
    assert abs(strike.end_index - first_extended) <= 1


def test_rest_and_twitches_are_not_movements():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 3.0, 1.0 / 30.0)
    still = REST + 0.005 * rng.standard_normal((t.size, 3))
    assert find_movements(t, still) == []
    twitch = still + min_jerk(t, 1.0, 0.2, np.zeros(3), np.array([0.0, 0.0, 0.04]))
    assert find_movements(t, twitch) == []       # 4 cm < min_amplitude_m
    assert len(find_movements(t, twitch, config=SegmentationConfig(min_amplitude_m=0.03))) == 1


def test_missing_frames_are_bridged():
    t, hand = reach_and_return(30.0)
    hand = hand.copy()
    hand[40:44] = np.nan
    moves = find_movements(t, hand)
    assert [m.kind for m in moves] == ['outward', 'return']


def test_bad_thresholds_are_refused():
    with pytest.raises(ValueError):
        SegmentationConfig(onset_fraction=0.5, peak_fraction=0.25)
    with pytest.raises(ValueError):
        SegmentationConfig(min_duration_s=-1.0)


MOCAP = pathlib.Path(__file__).resolve().parents[3] / 'shared' / 'data' / 'mocap' / 'smartbody'


@pytest.mark.skipif(not (MOCAP / 'segments.json').is_file(),
                    reason='the shared motion capture is not beside this checkout')
def test_real_reaches_are_found_within_two_frames_of_the_annotation():
    import csv
    import json
    annotations = json.loads((MOCAP / 'segments.json').read_text())
    for ann in annotations:
        rows = list(csv.DictReader(open(MOCAP / ann['clip'])))
        t = np.array([float(r['t']) for r in rows])
        hand = np.array([[float(r[f'hand_{a}']) - float(r[f'shoulder_{a}']) for a in 'xyz']
                         for r in rows])
        outward = [m for m in find_movements(t, hand) if m.kind == 'outward']
        best = min(outward, key=lambda m: abs(m.start_index - ann['outward_start_frame']))
        assert abs(best.start_index - ann['outward_start_frame']) <= 2, ann['clip']
        assert abs(best.end_index - ann['outward_end_frame']) <= 2, ann['clip']


@pytest.mark.parametrize('rate', [30.0, 120.0])
def test_the_rest_frames_bracket_the_movement(rate):
    # the fit takes the frames from where the hand leaves its rest to where it reaches the
    # next: the movement begins at 0.6 s and ends at 1.5 s. A minimum-jerk speed rises as
    # t^2, so the flank's linear extrapolation lands half-way between the true onset and
    # the 5 % crossing (53 ms after it); the cubic motions of the model rise as t, and
    # there it lands on the onset (test_ioc's whole bags at 7, 30 and 120 Hz)
    t, hand = reach_and_return(rate)
    reach = find_movements(t, hand)[0]
    frame = 1.0 / rate
    before, after = t[reach.rest_before_index], t[reach.rest_after_index]
    assert 0.6 - frame - 1e-9 <= before < reach.start_s
    assert reach.end_s < after <= 1.5 + frame + 1e-9
    half = TAU_5 * 0.9 / 2.0
    assert before == pytest.approx(0.6 + half, abs=frame + 1e-9)
    assert after == pytest.approx(1.5 - half, abs=frame + 1e-9)


def test_an_end_effect_of_a_noisy_track_does_not_hide_the_movement():
    # a window that ends on a bad frame: the spline's speed there may exceed any real speed,
    # and the high threshold is taken away from the window's ends
    rng = np.random.default_rng(5)
    t, hand = reach_and_return(30.0)
    hand = hand + 0.01 * rng.standard_normal(hand.shape)
    hand[-1] += np.array([0.0, 0.0, 0.25])
    moves = find_movements(t, hand)
    assert [m.kind for m in moves][:2] == ['outward', 'return'], moves


def test_a_jab_of_a_tenth_of_a_second_is_a_movement():
    # a jab from onset to full extension lasts 0.1-0.3 s (the shared punch clips)
    t = np.arange(0.0, 1.2, 1.0 / 30.0)
    guard, strike = np.array([0.20, 0.20, 0.0]), np.array([0.55, 0.22, 0.05])
    hand = min_jerk(t, 0.5, 0.16, guard, strike)
    moves = find_movements(t, hand, action='punch')
    assert len(moves) == 1 and moves[0].kind == 'outward', moves
