"""
ocr_nodes: optimal-control recognition of human arm actions (ROS 2 Jazzy).

The numerical core lives in :mod:`ocr_nodes.core` and never imports rclpy; the ROS nodes
are thin layers over it.
"""

__version__ = '0.1.0'
