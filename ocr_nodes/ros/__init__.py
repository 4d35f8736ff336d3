"""The ROS 2 layer: one thin node per executable, message conversions, parameters, the demo."""
