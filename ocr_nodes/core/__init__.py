"""
Pure numerical core of ocr_nodes (no rclpy, no message types).

Arm models and anthropometrics (thesis ch. 2, appendices A and B), forward optimal
control, inverse optimal control (ch. 3), the IMM-style auxiliary particle filter (ch. 4)
and rosbag2 I/O through the pure-Python ``rosbags`` package.
"""
