"""
End to end: a bag replayed into the running recognizer agrees with ``ocr recognize``.

The bundled 7 fps bag is played by the rosbags-based player into a recognizer process (real
Fast DDS on loopback); the posteriors a subscriber receives must equal, frame by frame, what
``ocr recognize`` computes offline on the same bag with the same seed and settings.
"""
import json
import pathlib
import signal
import subprocess
import time

from conftest import console_script
import numpy as np
import pytest

pytestmark = pytest.mark.ros
BAG = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_7hz'
PARTICLES, SEED, HEIGHT = 60, 11, 1.8


@pytest.fixture(scope='module')
def offline(ros_env):
    proc = subprocess.run([console_script('ocr'), 'recognize', str(BAG), '--particles',
                           str(PARTICLES), '--seed', str(SEED), '--height', str(HEIGHT),
                           '--json'], env=ros_env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_replayed_bag_posteriors_equal_offline_recognition(offline, ros_env, rclpy_context):
    from ocr_msgs.msg import ModePosterior
    import rclpy
    from visualization_msgs.msg import MarkerArray
    rec = subprocess.Popen(
        [console_script('recognizer'), '--ros-args', '-p', f'particles:={PARTICLES}',
         '-p', f'seed:={SEED}', '-p', f'height:={HEIGHT}', '-p', 'input_reliable:=true',
         '-p', 'input_queue_depth:=5000', '-p', 'max_fold:=1',
         '-p', f'min_particles:={PARTICLES}'],   # frame by frame, as offline: no real-time cuts
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    player = None
    try:
        node = rclpy.create_node('e2e_listener')
        posts, markers = [], []
        node.create_subscription(ModePosterior, 'mode_posterior', posts.append, 5000)
        # the markers are built only while the topic has a subscriber: this one
        node.create_subscription(MarkerArray, 'recognizer/markers', markers.append, 5000)
        frames = offline['frames']
        n_frames = len(frames['t'])
        deadline = time.monotonic() + 60
        while (node.count_publishers('mode_posterior') < 1
               or node.count_publishers('recognizer/markers') < 1) \
                and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        settle = time.monotonic() + 1.0     # the recognizer's side of the match as well
        while time.monotonic() < settle:
            rclpy.spin_once(node, timeout_sec=0.05)
        player = subprocess.Popen([console_script('bag_player'), str(BAG), '--rate', '5',
                                   '--no-restamp', '--topics', '/skeleton',
                                   '--wait-for-subscribers', '1'],
                                  env=ros_env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
        deadline = time.monotonic() + 240
        while len(posts) < n_frames and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        assert player.wait(timeout=60) == 0
    finally:
        for proc in (rec, player):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
    assert len(posts) == n_frames, f'{len(posts)} posteriors for {n_frames} frames'
    online = np.array([p.probabilities for p in posts])
    ref = np.array(frames['probabilities'])
    assert list(posts[0].modes) == offline['modes']
    # one MarkerArray a step: a sphere per mode (and the MAP path) in the input's frame
    assert len(markers) >= n_frames // 2, f'{len(markers)} marker arrays for {n_frames} frames'
    spheres = [m for m in markers[-1].markers if m.type == m.SPHERE]
    assert len(spheres) == len(offline['modes'])
    assert all(m.header.frame_id == markers[-1].markers[0].header.frame_id for m in spheres)
    np.testing.assert_allclose(online, ref, atol=1e-6)
    assert [p.map_index for p in posts] == frames['map']
    assert offline['accuracy'] > 0.8
    from ocr_msgs.msg import Skeleton3D
    from ocr_nodes.core.files import bags
    from rclpy.serialization import deserialize_message
    stamps = [deserialize_message(raw, Skeleton3D).header.stamp
              for _, _, _, raw in bags.iter_messages(BAG, ['/skeleton'])]
    assert [(p.header.stamp.sec, p.header.stamp.nanosec) for p in posts] == [
        (s.sec, s.nanosec) for s in stamps]     # input stamps passed through exactly
