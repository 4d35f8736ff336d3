"""
Skeleton ingest node: 3D skeleton tracks in, arm joint states and hand positions out.

Subscribes ``skeleton`` (ocr_msgs/Skeleton3D, sensor-data QoS) and, when ``marker_topic``
is set, an Azure-Kinect style ``visualization_msgs/MarkerArray`` of skeleton joints. Every
frame is validated (:class:`ocr_nodes.core.tracking.skeleton.FrameGate`), put into the body frame
(x forward, y left, z up, origin at the shoulder; thesis sec. 3.2) and converted by
inverse kinematics to the 4 joint angles of the 3D arm (appendix A). For each body it
publishes, under ``humans/bodies/<name>/`` with ``<name>`` the body id made topic-safe
(:func:`ocr_nodes.ros.params.topic_safe`),

* ``joint_states`` (sensor_msgs/JointState: ``r_shoulder_z``, ``r_shoulder_y``,
  ``r_shoulder_x``, ``r_elbow``, rad and rad/s; or, with ``joint_naming:=ros4hri``, the
  joints of ROS4HRI's human_description URDF, :mod:`ocr_nodes.core.model.human_description`),
* ``hand`` (geometry_msgs/PointStamped: the hand relative to the shoulder in the body
  frame, frame ``<body_id>/<side>_shoulder``),

and on ``/diagnostics`` the counts of accepted and rejected frames by reason, per body
(WARN above 5 % rejected over the last period) and in all (WARN also when ``max_bodies``
refused a body). A body unseen for ``body_timeout`` is forgotten and its publishers are
destroyed.

    ros2 run ocr_nodes skeleton_ingest --ros-args -p marker_topic:=/body_tracking_data
"""
from dataclasses import replace
import math
import time

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
import numpy as np
from ocr_msgs.msg import Skeleton3D
from ocr_nodes.core.model.human_description import (DEFAULT_JOINT_NAMING,
                                                    human_description_joint_names,
                                                    JOINT_NAMINGS, to_human_description)
from ocr_nodes.core.tracking.ingest import arm_joint_names, ArmIngest
from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig, group_markers, parse_joint_map
from ocr_nodes.ros import conversions
from ocr_nodes.ros.bodies import BodyTopics, frames_verdict, worst
from ocr_nodes.ros.params import input_qos, NodeParameters, printable_id
from ocr_nodes.ros.runner import spin
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray


def _joint_map_refusal(entries):
    try:
        parse_joint_map([e for e in entries if e])
    except ValueError as exc:
        return str(exc)
    return None


def _up_refusal(up):
    v = np.asarray(up, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        return 'must be three finite numbers, not all zero'
    return None


class SkeletonIngestNode(Node):
    """Thin ROS layer over :class:`FrameGate` and :class:`ArmIngest`."""

    def __init__(self, **kwargs):
        super().__init__('skeleton_ingest', **kwargs)
        gate = GateConfig()
        self.params = params = NodeParameters(self)
        self.side = params.declare('side', 'r', 'arm to model: "r" or "l"',
                                   choices=('r', 'l'), read_only=True)
        hand = params.declare('hand_joint', 'hand', 'distal joint of the arm: "hand" or '
                              '"wrist" (trackers without hands)', choices=('hand', 'wrist'),
                              read_only=True)
        up = params.declare('up', [0.0, 0.0, 1.0],
                            'upward vertical of the tracker frame (unit-free direction)',
                            check=_up_refusal, read_only=True)
        marker_topic = params.declare('marker_topic', '', 'MarkerArray skeleton topic '
                                      '(Azure Kinect style); empty = off', read_only=True)
        joint_map = params.declare('marker_joint_map', [''],
                                   'marker joint id to name, entries "12:r_shoulder"; '
                                   'empty = Azure Kinect Body Tracking ids',
                                   check=_joint_map_refusal, apply=self._set_joint_map)
        self.id_stride = params.declare(
            'marker_id_stride', 100, 'marker ids per body (marker id = body * stride + joint)',
            low=1, high=1_000_000, apply=lambda v: setattr(self, 'id_stride', int(v)))
        max_coord = params.declare(
            'max_abs_coordinate', gate.max_abs_coordinate_m,
            'coordinates beyond this are rejected as implausible (m)', low=0.01, high=1e6,
            apply=self._gate_setter('max_abs_coordinate_m'))
        min_conf = params.declare(
            'min_confidence', gate.min_confidence,
            'joints tracked with lower confidence are dropped (0..1)', low=0.0, high=1.0,
            apply=self._gate_setter('min_confidence'))
        min_interval = params.declare(
            'min_interval', gate.min_interval_s,
            'frames of a body closer than this are dropped as bursts (s)', low=0.0, high=60.0,
            apply=self._gate_setter('min_interval_s'))
        max_jump = params.declare(
            'max_clock_jump', gate.max_clock_jump_s,
            "a frame further than this from its body's clock is rejected; frames that "
            'follow it restart the body (s)', low=0.01, high=1e9,
            apply=self._gate_setter('max_clock_jump_s'))
        max_bodies = params.declare(
            'max_bodies', gate.max_bodies, 'bodies held at once; frames of more are refused',
            low=1, high=100_000, apply=self._gate_setter('max_bodies'))
        self.body_timeout = params.declare(
            'body_timeout', 5.0, 'a body unseen this long is forgotten, its topics '
            'destroyed (s)', low=0.05, high=86400.0,
            apply=lambda v: setattr(self, 'body_timeout', float(v)))
        self.joint_naming = params.declare(
            'joint_naming', DEFAULT_JOINT_NAMING, 'joint names of joint_states: "model" '
            '(r_shoulder_z, r_shoulder_y, r_shoulder_x, r_elbow) or "ros4hri" '
            '(human_description: r_y_shoulder_<id>, ...; positions only)',
            choices=JOINT_NAMINGS, apply=lambda v: setattr(self, 'joint_naming', v))
        self.period = params.declare('diagnostics_period', 1.0, 'period of /diagnostics (s)',
                                     low=0.01, high=3600.0, read_only=True)
        qos = input_qos(params)
        params.start()
        self._set_joint_map(joint_map)
        s = self.side
        self.gate = FrameGate(replace(
            gate, required=(f'{s}_shoulder', f'{s}_elbow', f'{s}_{hand}'),
            max_abs_coordinate_m=max_coord, min_confidence=min_conf,
            min_interval_s=min_interval, max_clock_jump_s=max_jump, max_bodies=max_bodies))
        self.ingest = ArmIngest(side=s, up=up)
        self.names = arm_joint_names(s)
        self.topics = BodyTopics(self, [('joint_states', JointState, 'joint_states', 10),
                                        ('hand', PointStamped, 'hand', 10)])
        self.last_seen = {}
        self.create_subscription(Skeleton3D, 'skeleton', self.on_skeleton, qos)
        if marker_topic:
            self.create_subscription(MarkerArray, marker_topic, self.on_markers,
                                     qos_profile_sensor_data)
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(self.period, self.housekeeping)

    def _set_joint_map(self, entries):
        self.joint_map = parse_joint_map([e for e in entries if e])

    def _gate_setter(self, field):
        def apply(value):
            self.gate.config = replace(self.gate.config, **{field: value})
        return apply

    def process_frame(self, body_id, stamp, frame_id, names, positions, confidences=(),
                      stamp_msg=None):
        """Validate, process and publish one raw frame; never raises on bad input."""
        frame, _ = self.gate.accept(body_id, stamp, frame_id, names, positions, confidences)
        if frame is None:
            return
        self.last_seen[body_id] = time.monotonic()
        if frame.restarted:
            self.ingest.forget(body_id)
            self.get_logger().info(f'body {printable_id(body_id)}: its clock jumped; '
                                   'restarted', throttle_duration_sec=5.0)
        sample = self.ingest.process(frame)
        if sample is None:
            self.gate.counts['no_arm'] += 1
            return
        pubs = self.topics.publishers(body_id)
        if pubs is None:
            self.gate.counts['name_taken'] += 1
            return
        header = Header(stamp=stamp_msg or conversions.seconds_to_stamp(frame.stamp),
                        frame_id=f'{body_id}/{self.side}_shoulder')
        if self.joint_naming == 'ros4hri':
            names = human_description_joint_names(self.side, self.topics.name(body_id))
            js = conversions.joint_state(header, names,
                                         to_human_description(sample.q, self.side))
        else:
            js = conversions.joint_state(header, self.names, sample.q, sample.qd)
        pubs['joint_states'].publish(js)
        pubs['hand'].publish(conversions.point_stamped(header, sample.hand))

    def on_skeleton(self, msg):
        """Handle one Skeleton3D message."""
        self.process_frame(*conversions.skeleton_fields(msg), stamp_msg=msg.header.stamp)

    def on_markers(self, msg):
        """Handle a MarkerArray of skeleton joints (Azure Kinect body tracking style)."""
        markers = conversions.skeleton_markers(msg)
        for body in group_markers(markers, self.joint_map, self.id_stride):
            self.process_frame(*body)

    def forget(self, body_id):
        """Drop everything held for a body: gate clock, ingest memory, publishers."""
        self.gate.forget(body_id)
        self.ingest.forget(body_id)
        self.topics.remove(body_id)
        self.last_seen.pop(body_id, None)

    def housekeeping(self):
        """Forget bodies that left and publish the frame counters on /diagnostics."""
        now = time.monotonic()
        for body_id in self.gate.bodies:
            if now - self.last_seen.get(body_id, -math.inf) > self.body_timeout:
                self.forget(body_id)
                self.get_logger().info(f'body {printable_id(body_id)} left')
        bodies, total = self.gate.take_period()
        counts = dict(self.gate.counts)
        counts['bodies'] = len(bodies)
        counts['period_frames'] = total['frames']
        counts['period_rejected'] = total['rejected']
        counts['period_too_many_bodies'] = total['too_many_bodies']
        level, text = frames_verdict(total, self.period)
        if total['too_many_bodies']:
            level = worst(level, 'WARN')
            text += (f"; {total['too_many_bodies']} frames of new bodies refused "
                     f'(max_bodies {self.gate.config.max_bodies} held)')
        statuses = [conversions.diagnostic_status(
            self, 'skeleton_ingest: frames', counts, level,
            f"{counts.get('accepted', 0)} accepted, {counts.get('rejected', 0)} rejected; "
            + text)]
        for body_id, c in bodies.items():
            level, text = frames_verdict(c, self.period)
            values = {'body_id': printable_id(body_id, 80), **c}
            statuses.append(conversions.diagnostic_status(
                self, f'skeleton_ingest: body {self.topics.name(body_id)}', values, level,
                text))
        self.diag_pub.publish(conversions.diagnostics(self, statuses))


def main(args=None):
    """Entry point of ``ros2 run ocr_nodes skeleton_ingest``."""
    spin(SkeletonIngestNode, args=args)


if __name__ == '__main__':
    main()
