"""
Skeleton ingest node: 3D skeleton tracks in, arm joint states and hand positions out.

Subscribes ``skeleton`` (ocr_msgs/Skeleton3D, sensor-data QoS) and, when ``marker_topic``
is set, an Azure-Kinect style ``visualization_msgs/MarkerArray`` of skeleton joints. Every
frame is validated (:class:`ocr_nodes.core.tracking.skeleton.FrameGate`), put into the body frame
(x forward, y left, z up, origin at the shoulder; thesis sec. 3.2) and converted by
inverse kinematics to the 4 joint angles of the 3D arm (appendix A). For each body it
publishes

* ``humans/bodies/<body_id>/joint_states`` (sensor_msgs/JointState: REP-155 style names
  ``r_shoulder_z``, ``r_shoulder_y``, ``r_shoulder_x``, ``r_elbow``, rad and rad/s), and
* ``humans/bodies/<body_id>/hand`` (geometry_msgs/PointStamped: the hand relative to the
  shoulder in the body frame, frame ``<body_id>/<side>_shoulder``),

and on ``/diagnostics`` the counts of accepted and rejected frames by reason.

    ros2 run ocr_nodes skeleton_ingest --ros-args -p marker_topic:=/body_tracking_data
"""
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from ocr_msgs.msg import Skeleton3D
from ocr_nodes.core.tracking.ingest import arm_joint_names, ArmIngest
from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig, group_markers, parse_joint_map
from ocr_nodes.ros import conversions
from ocr_nodes.ros.params import declare, input_qos, topic_safe
from ocr_nodes.ros.runner import spin
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray


class SkeletonIngestNode(Node):
    """Thin ROS layer over :class:`FrameGate` and :class:`ArmIngest`."""

    def __init__(self, **kwargs):
        super().__init__('skeleton_ingest', **kwargs)
        self.side = declare(self, 'side', 'r', 'arm to model: "r" or "l"')
        hand = declare(self, 'hand_joint', 'hand',
                       'distal joint of the arm: "hand" or "wrist" (trackers without hands)')
        up = declare(self, 'up', [0.0, 0.0, 1.0],
                     'upward vertical of the tracker frame (unit-free direction)')
        marker_topic = declare(self, 'marker_topic', '',
                               'MarkerArray skeleton topic (Azure Kinect style); empty = off')
        joint_map = declare(self, 'marker_joint_map', [''],
                            'marker joint id to name, entries "12:r_shoulder"; '
                            'empty = Azure Kinect Body Tracking ids')
        self.id_stride = declare(self, 'marker_id_stride', 100,
                                 'marker ids per body (marker id = body * stride + joint)')
        max_coord = declare(self, 'max_abs_coordinate', 50.0,
                            'coordinates beyond this are rejected as implausible (m)')
        min_conf = declare(self, 'min_confidence', 0.1,
                           'joints tracked with lower confidence are dropped (0..1)')
        min_interval = declare(self, 'min_interval', 0.0,
                               'frames of a body closer than this are dropped as bursts (s)')
        self.body_timeout = declare(self, 'body_timeout', 5.0,
                                    'a body unseen this long is forgotten (s)')
        period = declare(self, 'diagnostics_period', 1.0, 'period of /diagnostics (s)')
        if self.side not in ('r', 'l'):
            raise ValueError(f'parameter side must be "r" or "l", not {self.side!r}')
        if hand not in ('hand', 'wrist'):
            raise ValueError(f'parameter hand_joint must be "hand" or "wrist", not {hand!r}')
        self.joint_map = parse_joint_map([e for e in joint_map if e])
        s = self.side
        self.gate = FrameGate(GateConfig(
            required=(f'{s}_shoulder', f'{s}_elbow', f'{s}_{hand}'),
            max_abs_coordinate_m=max_coord,
            min_confidence=min_conf, min_interval_s=min_interval))
        self.ingest = ArmIngest(side=s, up=up)
        self.names = arm_joint_names(s)
        self.pubs = {}
        self.last_seen = {}
        self.create_subscription(Skeleton3D, 'skeleton', self.on_skeleton, input_qos(self))
        if marker_topic:
            self.create_subscription(MarkerArray, marker_topic, self.on_markers,
                                     qos_profile_sensor_data)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(period, self.housekeeping)

    def publishers_for(self, body_id):
        """Create (once) the per-body publishers."""
        if body_id not in self.pubs:
            ns = f'humans/bodies/{topic_safe(body_id)}'
            self.pubs[body_id] = (self.create_publisher(JointState, f'{ns}/joint_states', 10),
                                  self.create_publisher(PointStamped, f'{ns}/hand', 10))
            self.get_logger().info(f'new body {body_id!r}: publishing on {ns}/')
        return self.pubs[body_id]

    def process_frame(self, body_id, stamp, frame_id, names, positions, confidences=(),
                      stamp_msg=None):
        """Validate, process and publish one raw frame; never raises on bad input."""
        frame, _ = self.gate.accept(body_id, stamp, frame_id, names, positions, confidences)
        if frame is None:
            return
        sample = self.ingest.process(frame)
        if sample is None:
            self.gate.counts['no_arm'] += 1
            return
        self.last_seen[body_id] = time.monotonic()
        js_pub, hand_pub = self.publishers_for(body_id)
        header = Header(stamp=stamp_msg or conversions.seconds_to_stamp(frame.stamp),
                        frame_id=f'{body_id}/{self.side}_shoulder')
        js_pub.publish(conversions.joint_state(header, self.names, sample.q, sample.qd))
        hand_pub.publish(conversions.point_stamped(header, sample.hand))

    def on_skeleton(self, msg):
        """Handle one Skeleton3D message."""
        self.process_frame(*conversions.skeleton_fields(msg), stamp_msg=msg.header.stamp)

    def on_markers(self, msg):
        """Handle a MarkerArray of skeleton joints (Azure Kinect body tracking style)."""
        markers = conversions.skeleton_markers(msg)
        for body in group_markers(markers, self.joint_map, self.id_stride):
            self.process_frame(*body)

    def housekeeping(self):
        """Forget bodies that left and publish the frame counters on /diagnostics."""
        now = time.monotonic()
        for body_id, seen in list(self.last_seen.items()):
            if now - seen > self.body_timeout:
                self.gate.forget(body_id)
                self.ingest.forget(body_id)
                del self.last_seen[body_id]
        counts = dict(self.gate.counts)
        counts['bodies'] = len(self.last_seen)
        self.diag_pub.publish(conversions.diagnostics(
            self, 'skeleton_ingest: frames', counts,
            message=f"{counts.get('accepted', 0)} accepted, "
                    f"{counts.get('rejected', 0)} rejected"))


def main(args=None):
    """Entry point of ``ros2 run ocr_nodes skeleton_ingest``."""
    spin(SkeletonIngestNode, args=args)


if __name__ == '__main__':
    main()
