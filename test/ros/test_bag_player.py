"""The rosbags-based player republishes a bag's messages unchanged over loopback DDS."""
import subprocess
import time

from conftest import console_script
import numpy as np
from ocr_nodes.core.files import bags
import pytest

pytestmark = pytest.mark.ros


def _player(bag, env, *args):
    """Start ``bag_player`` on a bag, its output captured."""
    return subprocess.Popen([console_script('bag_player'), str(bag), *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _spin_until(node, done, timeout):
    """Spin ``node`` until ``done()`` or ``timeout`` seconds."""
    import rclpy
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)


def test_player_publishes_every_message_at_recorded_rate(tmp_path, ros_env, rclpy_context):
    from ocr_msgs.msg import ModeLabel, Skeleton3D
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    T, rate = 30, 30.0
    t = np.arange(T) / rate
    joints = {'r_shoulder': np.zeros((T, 3)), 'r_hand': np.c_[t, -t, 2 * t]}
    labels = ['a' if k < 15 else 'b' for k in range(T)]
    bags.write_skeleton_bag(tmp_path / 'bag', t, joints, labels=labels, storage='mcap')

    node = rclpy.create_node('player_test')
    got, got_labels = [], []
    node.create_subscription(Skeleton3D, '/skeleton',
                             lambda m: got.append((time.monotonic(), m)),
                             qos_profile_sensor_data)
    node.create_subscription(ModeLabel, '/truth', got_labels.append, 100)
    proc = _player(tmp_path / 'bag', ros_env, '--wait-for-subscribers', '1',
                   '--remap', '/skeleton/ground_truth:=/truth')
    try:
        _spin_until(node, lambda: len(got) >= T and len(got_labels) >= T, 30)
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
        node.destroy_node()
    assert proc.returncode == 0, out
    assert len(got) == T, out
    assert [m.mode for m in got_labels] == labels
    hand = np.array([[m.positions[1].x, m.positions[1].y, m.positions[1].z] for _, m in got])
    np.testing.assert_allclose(hand, joints['r_hand'], atol=1e-12)
    span = got[-1][0] - got[0][0]
    assert span == pytest.approx(t[-1], abs=0.25)   # recorded rate, loosely (CI machines)


def test_player_reports_a_missing_bag(tmp_path, ros_env):
    proc = subprocess.run([console_script('bag_player'), str(tmp_path / 'nope')],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'bag not found' in proc.stderr


def test_player_waits_for_the_subscribers_each_topic_needs(tmp_path, ros_env, rclpy_context):
    # two readers of /skeleton (as the ingest node and the recognizer in the demo): with
    # /skeleton=2 the player starts only when both are matched, so neither misses a frame
    from ocr_msgs.msg import Skeleton3D
    import rclpy

    T = 10
    t = np.arange(T) / 30.0
    bags.write_skeleton_bag(tmp_path / 'bag', t, {'r_shoulder': np.zeros((T, 3)),
                                                  'r_hand': np.c_[t, t, t]},
                            labels=['a'] * T)
    node = rclpy.create_node('player_wait_test')
    first, second = [], []
    node.create_subscription(Skeleton3D, '/skeleton', first.append, 100)
    proc = _player(tmp_path / 'bag', ros_env, '--wait-for-subscribers', '/skeleton=2',
                   '--wait-timeout', '60')
    try:
        _spin_until(node, lambda: False, 3.0)   # one reader only: nothing is played
        assert first == [] and proc.poll() is None
        node.create_subscription(Skeleton3D, '/skeleton', second.append, 100)
        _spin_until(node, lambda: len(first) >= T and len(second) >= T, 30)
        out = proc.communicate(timeout=20)[0]
    finally:
        proc.kill()
        node.destroy_node()
    assert proc.returncode == 0, out
    assert len(first) == T and len(second) == T, out


@pytest.mark.parametrize('argv, message', [
    (['--wait-for-subscribers', '/skeleton=two'], 'counts must be integers'),
    (['--wait-for-subscribers', '2', '/skeleton=1'], 'give one count N, or TOPIC=N'),
    (['--wait-for-subscribers', '/skeleton=-1'], 'counts must be >= 0')])
def test_player_rejects_bad_subscriber_counts(argv, message, capsys):
    from ocr_nodes.ros.bag_player_node import parse_args
    with pytest.raises(SystemExit) as exit_info:
        parse_args(['some_bag', *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_player_reports_a_wait_topic_that_is_not_in_the_bag(tmp_path, ros_env):
    T = 3
    bags.write_skeleton_bag(tmp_path / 'bag', np.arange(T) / 30.0,
                            {'r_shoulder': np.zeros((T, 3)), 'r_hand': np.zeros((T, 3))})
    proc = subprocess.run([console_script('bag_player'), str(tmp_path / 'bag'),
                           '--wait-for-subscribers', '/skeletn=1'],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert '/skeletn' in proc.stderr and 'not in the bag' in proc.stderr


def test_player_restamps_from_now_and_publishes_clock(tmp_path, ros_env, rclpy_context):
    # recorded stamps (years old in a real bag) made stamp-based latency read years; by
    # default each play is stamped from now with the recorded intervals kept exactly
    from ocr_msgs.msg import Skeleton3D
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock

    T = 12
    t = np.arange(T) / 30.0
    bags.write_skeleton_bag(tmp_path / 'bag', t, {'r_shoulder': np.zeros((T, 3)),
                                                  'r_hand': np.c_[t, t, t]})
    recorded = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in _read(tmp_path / 'bag')]
    node = rclpy.create_node('player_restamp_test')
    got, clock = [], []
    node.create_subscription(Skeleton3D, '/skeleton', got.append, 100)
    node.create_subscription(Clock, '/clock', clock.append,
                             QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT))
    t_start = time.time()
    proc = _player(tmp_path / 'bag', ros_env, '--wait-for-subscribers', '1', '--clock', '50',
                   '--loop')
    try:
        _spin_until(node, lambda: len(got) >= T + 3, 30)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        node.destroy_node()
    ns = [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in got]
    first = ns[0] * 1e-9
    assert t_start - 1.0 < first < time.time(), (first, t_start)
    rec_ns = [s * 1_000_000_000 + n for s, n in recorded]
    assert np.diff(ns[:T]).tolist() == np.diff(rec_ns).tolist()    # intervals exactly
    assert ns[T] > ns[T - 1]                # the loop goes on forward in time, not back
    assert len(clock) >= 10
    clock_s = [c.clock.sec + 1e-9 * c.clock.nanosec for c in clock]
    assert all(b >= a for a, b in zip(clock_s, clock_s[1:T]))
    assert abs(clock_s[0] - first) < 1.0


def test_player_no_restamp_keeps_the_recorded_bytes(tmp_path, ros_env, rclpy_context):
    from ocr_msgs.msg import Skeleton3D
    import rclpy
    T = 5
    t = np.arange(T) / 30.0
    bags.write_skeleton_bag(tmp_path / 'bag', t, {'r_shoulder': np.zeros((T, 3)),
                                                  'r_hand': np.c_[t, t, t]})
    recorded = [(m.header.stamp.sec, m.header.stamp.nanosec) for m in _read(tmp_path / 'bag')]
    node = rclpy.create_node('player_norestamp_test')
    got = []
    node.create_subscription(Skeleton3D, '/skeleton', got.append, 100)
    proc = _player(tmp_path / 'bag', ros_env, '--wait-for-subscribers', '1', '--no-restamp')
    try:
        _spin_until(node, lambda: len(got) >= T, 30)
        proc.communicate(timeout=20)
    finally:
        proc.kill()
        node.destroy_node()
    assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in got] == recorded


def _read(bag):
    from ocr_msgs.msg import Skeleton3D
    from rclpy.serialization import deserialize_message
    return [deserialize_message(raw, Skeleton3D)
            for _, _, _, raw in bags.iter_messages(bag, ['/skeleton'])]
