"""
A small rosbag2 player built on ``rosbags`` (``ros2 bag play`` is not available as wheels).

Republishes every message of a bag (sqlite3 or mcap) on its recorded topic, at its recorded
rate (scaled by ``--rate``), as the raw CDR bytes stored in the bag, so any message type
whose Python package is importable works unchanged. On a full ROS install
``ros2 bag play`` plays the same bags.

    ros2 run ocr_nodes bag_player bags/demo_reach_30hz --rate 1.0
"""
import argparse
import importlib
import sys
import time

from ocr_nodes.core.files import bags
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy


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
    args = p.parse_args(argv)
    if args.rate <= 0:
        p.error('--rate must be positive')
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
        self.pubs = {t: self.create_publisher(message_class(ty), remap.get(t, t), qos)
                     for t, ty in topics.items()}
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

    def play_once(self):
        """Publish the whole bag once at the recorded rate; return messages published."""
        t_wall0, t_bag0, count = None, None, 0
        for topic, _, ns, raw in bags.iter_messages(self.args.bag, list(self.pubs)):
            if t_wall0 is None:
                t_wall0, t_bag0 = time.monotonic(), ns
            due = t_wall0 + (ns - t_bag0) * 1e-9 / self.args.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if not rclpy.ok():
                break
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
