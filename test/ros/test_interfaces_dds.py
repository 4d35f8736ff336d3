"""Custom ocr_msgs types cross process boundaries over real Fast DDS on loopback."""
import os
import pathlib
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.ros
PEER = pathlib.Path(__file__).parent / 'peers' / 'interface_peer.py'


@pytest.fixture
def peer(ros_env):
    proc = subprocess.Popen([sys.executable, str(PEER), '--lifetime', '60'], env=ros_env)
    yield proc
    proc.terminate()
    proc.wait(timeout=10)


def _spin_until(node, predicate, timeout):
    import rclpy
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not predicate():
        rclpy.spin_once(node, timeout_sec=0.05)
    return predicate()


def test_environment_is_loopback_only():
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 1 <= int(os.environ['ROS_DOMAIN_ID']) <= 100


def test_skeleton_and_posterior_cross_processes(peer, rclpy_context):
    from geometry_msgs.msg import Point
    from ocr_msgs.msg import ModePosterior, Skeleton3D
    import rclpy
    from rclpy.qos import qos_profile_sensor_data

    node = rclpy.create_node('interface_test')
    got = []
    node.create_subscription(ModePosterior, 'posterior', got.append, 10)
    pub = node.create_publisher(Skeleton3D, 'skeleton', qos_profile_sensor_data)
    msg = Skeleton3D()
    msg.header.frame_id = 'world'
    msg.header.stamp.sec = 123
    msg.header.stamp.nanosec = 456
    msg.body_id = 'alice'
    msg.joint_names = ['r_shoulder', 'r_elbow', 'r_hand']
    msg.positions = [Point(x=0.0, y=0.0, z=1.0), Point(x=0.0, y=0.0, z=3.0),
                     Point(x=0.0, y=4.0, z=0.0)]
    msg.confidences = [0.5, 0.25, 1.0]

    def publish_and_check():
        pub.publish(msg)
        return bool(got)
    try:
        assert _spin_until(node, publish_and_check, 20.0), 'no ModePosterior from the peer'
    finally:
        node.destroy_node()
    out = got[0]
    assert out.body_id == 'alice'
    assert out.header.stamp.sec == 123 and out.header.stamp.nanosec == 456
    assert out.header.frame_id == 'world'
    assert list(out.modes) == ['r_shoulder', 'r_elbow', 'r_hand']
    assert list(out.probabilities) == pytest.approx([1 / 8, 3 / 8, 4 / 8], abs=1e-12)
    assert out.map_index == 2 and out.map_mode == 'r_hand'
    assert out.effective_sample_size == 3.0
    assert out.log_likelihood == pytest.approx(1.75)


def test_fit_cost_weights_service_call_returns(peer, rclpy_context):
    from ocr_msgs.srv import FitCostWeights
    import rclpy

    node = rclpy.create_node('interface_client')
    try:
        client = node.create_client(FitCostWeights, 'fit_echo')
        assert client.wait_for_service(timeout_sec=20.0)
        req = FitCostWeights.Request()
        req.bag_path = 'demo_reach_30hz'
        req.topic = '/skeleton'
        req.action = 'reach'
        req.start_time, req.end_time = 1.5, 4.0
        req.target.x, req.target.y = 0.25, -0.5
        req.height, req.mass = 1.7, 70.0
        future = client.call_async(req)
        rclpy.spin_until_future_complete(node, future, timeout_sec=20.0)
        res = future.result()
    finally:
        node.destroy_node()
    assert res is not None
    assert res.success
    assert res.message == 'demo_reach_30hz|/skeleton|reach'
    assert res.log10_wp == pytest.approx(1.95)
    assert res.log10_wv == pytest.approx(69.5)
    assert res.tf == pytest.approx(2.5)
    assert res.cluster == 7
