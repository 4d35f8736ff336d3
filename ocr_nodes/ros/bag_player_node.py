"""
A small rosbag2 player built on ``rosbags`` (``ros2 bag play`` is not available as wheels).

Republishes every message of a bag (sqlite3 or mcap) on its recorded topic, at its recorded
rate (scaled by ``--rate``). With ``--restamp`` (the default) a message with a ``header``
gets ``header.stamp`` shifted by one offset per play, so that the first message of the play
is stamped now and the recorded intervals are kept exactly (at ``--rate 1`` every stamp is
its publication time; each ``--loop`` starts from now again, so stamps never run backwards);
``--no-restamp`` publishes the raw CDR bytes stored in the bag unchanged, recorded stamps
included. ``--clock [HZ]`` publishes ``/clock`` (rosgraph_msgs/Clock) with the bag's time,
shifted like the stamps, for nodes run with ``use_sim_time:=true``. On a full ROS install
``ros2 bag play`` plays the same bags.

    ros2 run ocr_nodes bag_player bags/demo_reach_30hz --rate 1.0
"""
import argparse
import importlib
import sys
import time

from builtin_interfaces.msg import Time
from ocr_nodes.core.files import bags
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock


def message_class(msgtype):
    """Import the Python class of a ROS type name such as ``ocr_msgs/msg/Skeleton3D``."""
    pkg, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.{kind}'), name)


def parse_args(argv):
    """Parse the player's command line (ROS arguments already removed)."""
    p = argparse.ArgumentParser(prog='bag_player', description=__doc__.strip().splitlines()[0])
    p.add_argument('bag', help='bag directory (sqlite3 or mcap)')
    p.add_argument('--rate', type=float, default=1.0, help='playback speed factor (1 = recorded)')
    p.add_argument('--topics', nargs='*', default=None, help='only these topics (default all)')
    p.add_argument('--remap', nargs='*', default=[], metavar='FROM:=TO',
                   help='publish topic FROM under the name TO')
    p.add_argument('--wait-for-subscribers', nargs='+', default=['0'], metavar='N',
                   help='wait until every topic has at least N subscribers before playing; '
                        'or TOPIC=N entries, one per topic that needs them (e.g. '
                        '/skeleton=2 when two nodes read it)')
    p.add_argument('--wait-timeout', type=float, default=30.0,
                   help='seconds to wait for subscribers before playing anyway')
    p.add_argument('--start-delay', type=float, default=0.0, help='seconds before playing')
    p.add_argument('--loop', action='store_true', help='play the bag again and again')
    p.add_argument('--restamp', action=argparse.BooleanOptionalAction, default=True,
                   help='shift header stamps so that each play starts now, recorded intervals '
                        'kept (default); --no-restamp publishes the recorded bytes unchanged')
    p.add_argument('--clock', nargs='?', type=float, const=40.0, default=0.0, metavar='HZ',
                   help='publish /clock (the bag time, shifted as the stamps) at HZ '
                        '(default 40 when given without a value) for use_sim_time nodes')
    args = p.parse_args(argv)
    if args.rate <= 0:
        p.error('--rate must be positive')
    if args.clock < 0 or args.clock != args.clock:
        p.error('--clock must be a rate >= 0 (Hz)')
    try:
        args.wait_for_subscribers = _subscriber_counts(args.wait_for_subscribers)
    except ValueError as exc:
        p.error(f'--wait-for-subscribers: {exc}')
    return args


def _subscriber_counts(entries):
    """Parse ``N`` (every topic) or ``TOPIC=N`` entries into {topic or None: N}."""
    if len(entries) == 1 and '=' not in entries[0]:
        counts = {None: entries[0]}
    else:
        if any('=' not in e for e in entries):
            raise ValueError('give one count N, or TOPIC=N entries')
        counts = dict(e.rsplit('=', 1) for e in entries)
    try:
        counts = {t: int(n) for t, n in counts.items()}
    except ValueError:
        raise ValueError('counts must be integers') from None
    if any(n < 0 for n in counts.values()):
        raise ValueError('counts must be >= 0')
    return counts


class BagPlayer(Node):
    """Publishes the messages of one bag at their recorded times."""

    def __init__(self, args):
        super().__init__('bag_player')
        self.args = args
        topics = bags.bag_topics(args.bag)
        if args.topics:
            missing = sorted(set(args.topics) - set(topics))
            if missing:
                raise bags.BagError(f'topics {missing} not in bag (has {sorted(topics)})')
            topics = {t: topics[t] for t in args.topics}
        unknown = sorted(t for t in args.wait_for_subscribers if t is not None and t not in topics)
        if unknown:
            raise bags.BagError(f'--wait-for-subscribers: topic(s) {", ".join(unknown)} are not '
                                f'in the bag')
        remap = dict(r.split(':=', 1) for r in args.remap)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.types = {t: message_class(ty) for t, ty in topics.items()}
        self.pubs = {t: self.create_publisher(self.types[t], remap.get(t, t), qos)
                     for t in topics}
        self.stamped = {t for t, cls in self.types.items()
                        if 'header' in cls.get_fields_and_field_types()}
        self.clock_pub = None
        if args.clock > 0:
            self.clock_pub = self.create_publisher(
                Clock, '/clock', QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.published = 0

    def wait_for_subscribers(self):
        """Block until each publisher has enough subscribers (or the timeout passes)."""
        counts = self.args.wait_for_subscribers
        need = {t: counts.get(t, counts.get(None, 0)) for t in self.pubs}
        deadline = time.monotonic() + self.args.wait_timeout
        while any(need.values()) and time.monotonic() < deadline:
            if all(self.pubs[t].get_subscription_count() >= n for t, n in need.items()):
                return True
            rclpy.spin_once(self, timeout_sec=0.05)
        return not any(need.values())

    def _restamped(self, topic, raw, offset_ns):
        """Return the message's CDR bytes with ``header.stamp`` moved by ``offset_ns``."""
        msg = deserialize_message(raw, self.types[topic])
        ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + offset_ns
        msg.header.stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return serialize_message(msg)

    def _publish_clock(self, bag_ns):
        self.clock_pub.publish(Clock(clock=Time(sec=bag_ns // 1_000_000_000,
                                                nanosec=bag_ns % 1_000_000_000)))

    def _wait_until(self, due, t_wall0, t_bag0, offset_ns):
        """Sleep until wall time ``due``, publishing /clock on the way when asked."""
        period = 1.0 / self.args.clock if self.clock_pub is not None else None
        while True:
            now = time.monotonic()
            if period is not None:
                bag_now = t_bag0 + int((now - t_wall0) * self.args.rate * 1e9)
                self._publish_clock(bag_now + offset_ns)
            if now >= due or not rclpy.ok():
                return
            time.sleep(min(due - now, period) if period is not None else due - now)

    def play_once(self):
        """Publish the whole bag once at the recorded rate; return messages published."""
        t_wall0, t_bag0, offset_ns, count = None, None, 0, 0
        for topic, _, ns, raw in bags.iter_messages(self.args.bag, list(self.pubs)):
            if t_wall0 is None:
                t_wall0, t_bag0 = time.monotonic(), ns
                if self.args.restamp:
                    offset_ns = time.time_ns() - ns
            due = t_wall0 + (ns - t_bag0) * 1e-9 / self.args.rate
            self._wait_until(due, t_wall0, t_bag0, offset_ns)
            if not rclpy.ok():
                break
            if self.args.restamp and topic in self.stamped:
                raw = self._restamped(topic, raw, offset_ns)
            self.pubs[topic].publish(raw)
            count += 1
        self.published += count
        return count


def main(argv=None):
    """Entry point of ``ros2 run ocr_nodes bag_player``."""
    argv = sys.argv if argv is None else argv
    args = parse_args(rclpy.utilities.remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node = None
    try:
        node = BagPlayer(args)
        if not node.wait_for_subscribers():
            node.get_logger().warning('playing although not every topic has subscribers')
        time.sleep(args.start_delay)
        while True:
            n = node.play_once()
            node.get_logger().info(f'played {n} messages from {args.bag}')
            if not args.loop or not rclpy.ok():
                break
        time.sleep(0.5)   # let the last reliable messages drain before the node goes
    except bags.BagError as exc:
        print(f'bag_player: {exc}', file=sys.stderr)
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
