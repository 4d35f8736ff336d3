"""skeleton_ingest over real DDS: joint angles and hand positions from 3D tracks."""
import subprocess
import time

from conftest import console_script
import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
import pytest

pytestmark = pytest.mark.ros

YAW = 0.6
R = np.array([[np.cos(YAW), -np.sin(YAW), 0], [np.sin(YAW), np.cos(YAW), 0], [0, 0, 1]])
ORIGIN = np.array([1.0, -2.0, 1.45])


def world(p):
    return R @ np.asarray(p) + ORIGIN


def _arm_frames(n=12):
    arm = Arm3D(arm_params(1.75, 70.0))
    s = np.linspace(0, 1, n)[:, None]
    qs = (1 - s) * np.array([0.1, -0.1, 1.4, 0.3]) + s * np.array([0.6, -0.4, 0.4, 1.1])
    return arm, qs


@pytest.fixture(scope='module', params=['events', 'single'])
def ingest(ros_env, request):
    # both executors of ocr_nodes.ros.runner: the default and its fallback
    proc = subprocess.Popen([console_script('skeleton_ingest'), '--ros-args', '-p',
                             'marker_topic:=markers', '-p', 'diagnostics_period:=0.2'],
                            env=dict(ros_env, OCR_EXECUTOR=request.param),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    proc.wait(timeout=20)


def _settle(node, seconds=1.0):
    # matching completes on both sides a little after get_subscription_count() > 0;
    # best-effort samples sent before that are lost, as they would be on any DDS
    import rclpy
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)


def _skeleton(arm, q, t, body='7', bad=None):
    from geometry_msgs.msg import Point
    from ocr_msgs.msg import Skeleton3D
    pts = {'r_shoulder': world([0, 0, 0]), 'r_elbow': world(arm.elbow(q)),
           'r_hand': world(arm.fk(q)), 'l_shoulder': world([0, 0.36, 0])}
    msg = Skeleton3D(body_id=body, joint_names=list(pts))
    msg.header.frame_id = 'mocap'
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(t), int((t % 1) * 1e9)
    msg.positions = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in pts.values()]
    if bad == 'nan':
        msg.positions[2].x = float('nan')
    elif bad == 'mismatch':
        msg.joint_names = msg.joint_names[:2]
    elif bad == 'huge':
        msg.positions[1].z = 1e12
    return msg


def test_joint_states_and_hand_from_skeletons(ingest, rclpy_context):
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PointStamped
    from ocr_msgs.msg import Skeleton3D
    import rclpy
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    arm, qs = _arm_frames()
    node = rclpy.create_node('ingest_test')
    js, hands, diags = [], [], []
    node.create_subscription(JointState, 'humans/bodies/b7/joint_states', js.append, 50)
    node.create_subscription(PointStamped, 'humans/bodies/b7/hand', hands.append, 50)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 50)
    pub = node.create_publisher(Skeleton3D, 'skeleton', qos_profile_sensor_data)
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    _settle(node)
    msgs = []
    for k, q in enumerate(qs):
        msgs.append(_skeleton(arm, q, 100.0 + k / 30))
        if k == 3:
            msgs += [_skeleton(arm, q, 100.2, bad=b) for b in ('nan', 'mismatch', 'huge')]
            msgs.append(_skeleton(arm, q, 99.0))      # time going backwards
    for m in msgs:
        pub.publish(m)
        t_end = time.monotonic() + 0.03
        while time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.01)
    deadline = time.monotonic() + 10
    while len(js) < len(qs) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    deadline = time.monotonic() + 5
    final = {'rejected': '4', 'accepted': str(len(qs))}
    while time.monotonic() < deadline and not any(
            final.items() <= {v.key: v.value for v in d.status[0].values}.items()
            for d in diags if d.status[0].name.startswith('skeleton_ingest')):
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    assert ingest.poll() is None, 'ingest died'
    assert len(js) == len(qs) and len(hands) == len(qs), [
        (m.header.stamp.sec, m.header.stamp.nanosec) for m in js]
    assert list(js[0].name) == ['r_shoulder_z', 'r_shoulder_y', 'r_shoulder_x', 'r_elbow']
    q_got = np.array([m.position for m in js])
    np.testing.assert_allclose(q_got, qs, atol=1e-9)
    hand = np.array([[m.point.x, m.point.y, m.point.z] for m in hands])
    np.testing.assert_allclose(hand, arm.fk(qs), atol=1e-9)
    assert hands[0].header.frame_id == '7/r_shoulder'
    qd = np.array([m.velocity for m in js])
    np.testing.assert_allclose(qd[2], (qs[2] - qs[1]) * 30, rtol=1e-6)
    vals = [{v.key: v.value for v in d.status[0].values} for d in diags
            if d.status[0].name.startswith('skeleton_ingest')]
    last = vals[-1]
    assert last['accepted'] == str(len(qs)) and last['rejected'] == '4'
    assert last['malformed'] == '1' and last['stale_stamp'] == '1'


def test_marker_array_input(ingest, rclpy_context):
    import rclpy
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import Marker, MarkerArray

    arm, qs = _arm_frames(3)
    node = rclpy.create_node('ingest_marker_test')
    js = []
    node.create_subscription(JointState, 'humans/bodies/b2/joint_states', js.append, 50)
    pub = node.create_publisher(MarkerArray, 'markers', 10)
    deadline = time.monotonic() + 20
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    _settle(node)
    for k, q in enumerate(qs):
        arr = MarkerArray()
        for jid, p in ((12, [0, 0, 0]), (13, arm.elbow(q)), (15, arm.fk(q)),
                       (5, [0, 0.36, 0]), (99, [5, 5, 5])):
            m = Marker(id=200 + jid)
            m.header.frame_id = 'depth_camera_link'
            m.header.stamp.sec = 50 + k
            w = world(p)
            m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, w)
            arr.markers.append(m)
        pub.publish(arr)
    deadline = time.monotonic() + 10
    while len(js) < len(qs) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    np.testing.assert_allclose(np.array([m.position for m in js]), qs, atol=1e-9)
