"""
Peer process for the interface tests: proves the ocr_msgs types cross process boundaries.

Subscribes ``skeleton`` (ocr_msgs/Skeleton3D) and answers each message on ``posterior``
(ocr_msgs/ModePosterior) with values computed from it; offers ``fit_echo``
(ocr_msgs/FitCostWeights) which answers from the request's fields. Exits after
``--lifetime`` seconds.
"""
import argparse
import math
import time

from ocr_msgs.msg import ModePosterior, Skeleton3D
from ocr_msgs.srv import FitCostWeights
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import qos_profile_sensor_data


class InterfacePeer(Node):

    def __init__(self):
        super().__init__('interface_peer')
        self.pub = self.create_publisher(ModePosterior, 'posterior', 10)
        self.create_subscription(Skeleton3D, 'skeleton', self.on_skeleton,
                                 qos_profile_sensor_data)
        self.create_service(FitCostWeights, 'fit_echo', self.on_fit)

    def on_skeleton(self, msg):
        norms = [math.sqrt(p.x ** 2 + p.y ** 2 + p.z ** 2) for p in msg.positions]
        total = sum(norms) or 1.0
        out = ModePosterior()
        out.header = msg.header
        out.body_id = msg.body_id
        out.modes = list(msg.joint_names)
        out.probabilities = [n / total for n in norms]
        out.map_index = max(range(len(norms)), key=norms.__getitem__) if norms else 0
        out.map_mode = out.modes[out.map_index] if norms else ''
        out.effective_sample_size = float(len(msg.confidences))
        out.log_likelihood = float(sum(msg.confidences))
        self.pub.publish(out)

    def on_fit(self, request, response):
        response.success = request.action == 'reach'
        response.message = f'{request.bag_path}|{request.topic}|{request.action}'
        response.log10_wp = request.target.x + request.height
        response.log10_wv = request.target.y + request.mass
        response.tf = request.end_time - request.start_time
        response.cluster = 7
        return response


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument('--lifetime', type=float, default=60.0)
    args = parser.parse_args()
    rclpy.init()
    node = InterfacePeer()
    deadline = time.monotonic() + args.lifetime
    try:
        while rclpy.ok() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
