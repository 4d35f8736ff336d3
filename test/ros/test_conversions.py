"""Conversions: the recognizer's RViz markers and the MarkerArray skeleton input, by field."""
from types import SimpleNamespace

from builtin_interfaces.msg import Time
import numpy as np
from ocr_nodes.core.recognition.primitives import Primitive
from ocr_nodes.ros import conversions
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

HEADER = Header(stamp=Time(sec=12, nanosec=345), frame_id='camera_depth_frame')
PRIMITIVES = [Primitive('reach_a', 'reach', (0.4, -0.1, -0.2), 100.0, 1.0),
              Primitive('punch_b', 'punch', (0.6, 0.1), 10.0, 0.1)]


def test_posterior_markers_spheres_and_path():
    path = np.array([[0.1, 0.0, -0.3], [0.2, 0.05, -0.25]])
    result = SimpleNamespace(probabilities=np.array([0.75, 0.25]), predicted_hand_path=path)
    arr = conversions.posterior_markers(HEADER, 'ocr/7', PRIMITIVES, result)
    assert [m.id for m in arr.markers] == [0, 1, 100]
    assert all(m.header == HEADER and m.ns == 'ocr/7' for m in arr.markers)
    a, b, line = arr.markers
    assert a.type == b.type == Marker.SPHERE and a.action == b.action == Marker.ADD
    assert (a.pose.position.x, a.pose.position.y, a.pose.position.z) == (0.4, -0.1, -0.2)
    assert (b.pose.position.x, b.pose.position.y, b.pose.position.z) == (0.6, 0.0, 0.1)
    assert a.pose.orientation.w == 1.0 and a.scale.x == a.scale.y == a.scale.z == 0.06
    assert (a.color.r, a.color.g, a.color.b, a.color.a) == (0.75, 0.2, 0.25, 0.85)
    assert (b.color.r, b.color.g, b.color.b, b.color.a) == (0.25, 0.2, 0.75, 0.55)
    assert line.type == Marker.LINE_STRIP and line.action == Marker.ADD
    assert line.scale.x == 0.01 and (line.color.g, line.color.a) == (1.0, 1.0)
    assert [(p.x, p.y, p.z) for p in line.points] == [tuple(p) for p in path]


def test_posterior_markers_without_path_deletes_the_line():
    result = SimpleNamespace(probabilities=[0.5, 0.5], predicted_hand_path=np.zeros((0, 3)))
    line = conversions.posterior_markers(HEADER, 'ocr/7', PRIMITIVES, result).markers[-1]
    assert line.id == 100 and line.action == Marker.DELETE and not line.points


def test_posterior_markers_in_the_tracker_frame_with_a_lifetime():
    # markers used to be in a body frame nobody publishes ('0/r_shoulder') and lived
    # forever; they are now in the input's frame, placed with the body's latest pose
    from ocr_nodes.core.tracking.ingest import ArmSample
    yaw = 0.7
    rotation = np.array([[np.cos(yaw), np.sin(yaw), 0], [-np.sin(yaw), np.cos(yaw), 0],
                         [0, 0, 1.0]])       # rows: body axes in the tracker frame
    shoulder = np.array([1.0, -2.0, 1.4])
    sample = ArmSample(stamp=0.0, q=np.zeros(4), qd=np.zeros(4), hand=np.zeros(3),
                       elbow=np.zeros(3), upper_arm_length=0.3, forearm_length=0.4,
                       rotation=rotation, shoulder=shoulder)
    path = np.array([[0.1, 0.0, -0.3], [0.2, 0.05, -0.25]])
    result = SimpleNamespace(probabilities=np.array([0.75, 0.25]), predicted_hand_path=path)
    arr = conversions.posterior_markers(HEADER, 'ocr/b7', PRIMITIVES, result,
                                        to_frame=sample.to_tracker, lifetime_s=0.25)
    a, b, line = arr.markers
    assert all(m.header.frame_id == 'camera_depth_frame' for m in arr.markers)
    assert all((m.lifetime.sec, m.lifetime.nanosec) == (0, 250_000_000) for m in arr.markers)
    for marker, body_point in ((a, (0.4, -0.1, -0.2)), (b, (0.6, 0.0, 0.1))):
        want = shoulder + rotation.T @ np.array(body_point)
        got = (marker.pose.position.x, marker.pose.position.y, marker.pose.position.z)
        np.testing.assert_allclose(got, want, atol=1e-12)
        # back in the body frame, as ArmIngest measured it
        np.testing.assert_allclose(rotation @ (np.array(got) - shoulder), body_point,
                                   atol=1e-12)
    np.testing.assert_allclose([(p.x, p.y, p.z) for p in line.points],
                               shoulder + path @ rotation, atol=1e-12)


def test_delete_markers_clears_one_namespace():
    arr = conversions.delete_markers(HEADER, 'ocr/b7')
    (m,) = arr.markers
    assert m.action == Marker.DELETEALL and m.ns == 'ocr/b7' and m.header == HEADER


def test_diagnostic_levels():
    from diagnostic_msgs.msg import DiagnosticStatus
    node = SimpleNamespace(get_fully_qualified_name=lambda: '/x')
    for level in ('OK', 'WARN', 'ERROR'):
        st = conversions.diagnostic_status(node, 'n', {'a': 1}, level, 'm')
        assert st.level == getattr(DiagnosticStatus, level)
        assert [(v.key, v.value) for v in st.values] == [('a', '1')]


def test_skeleton_markers():
    arr = MarkerArray()
    for k, xyz in enumerate([(0.0, 0.1, 1.4), (0.2, -0.3, 1.0)]):
        m = Marker(id=200 + k, header=Header(stamp=Time(sec=3, nanosec=500_000_000 + k),
                                             frame_id='depth_camera_link'))
        m.pose.position.x, m.pose.position.y, m.pose.position.z = xyz
        arr.markers.append(m)
    out = conversions.skeleton_markers(arr)
    assert [(i, f, p) for i, _, f, p in out] == [(200, 'depth_camera_link', (0.0, 0.1, 1.4)),
                                                 (201, 'depth_camera_link', (0.2, -0.3, 1.0))]
    np.testing.assert_allclose([s for _, s, _, _ in out], [3.5, 3.5 + 1e-9], rtol=0, atol=1e-12)


def test_seconds_to_stamp_carries_into_the_second():
    # 100.9999999999 s used to become (100, 0): a stamp a second early
    for t in (100.0, 100.9999999999, 100.9999999996, 0.5, 1.7e9 + 0.25, 2.15e9):
        stamp = conversions.seconds_to_stamp(t)
        assert 0 <= stamp.nanosec < 1_000_000_000
        assert abs(conversions.stamp_to_seconds(stamp) - t) <= 1e-9 + 1e-16 * t
