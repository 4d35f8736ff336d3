"""Conversions: the recognizer's RViz markers and the MarkerArray skeleton input, by field."""
from types import SimpleNamespace

from builtin_interfaces.msg import Time
import numpy as np
from ocr_nodes.core.recognition.primitives import Primitive
from ocr_nodes.ros import conversions
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

HEADER = Header(stamp=Time(sec=12, nanosec=345), frame_id='7/r_shoulder')
PRIMITIVES = [Primitive('reach_a', 'reach', (0.4, -0.1, -0.2), 100.0, 1.0),
              Primitive('punch_b', 'punch', (0.6, 0.1), 10.0, 0.1)]


def test_posterior_markers_spheres_and_path():
    path = np.array([[0.1, 0.0, -0.3], [0.2, 0.05, -0.25]])
    result = SimpleNamespace(probabilities=np.array([0.75, 0.25]), predicted_hand_path=path)
    arr = conversions.posterior_markers(HEADER, '7', PRIMITIVES, result)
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
    line = conversions.posterior_markers(HEADER, '7', PRIMITIVES, result).markers[-1]
    assert line.id == 100 and line.action == Marker.DELETE and not line.points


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
