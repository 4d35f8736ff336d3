"""Parameter declaration with descriptors (units stated), shared by the nodes."""
from rcl_interfaces.msg import ParameterDescriptor


def declare(node, name, default, description, read_only=False):
    """
    Declare one parameter with a descriptor and return its value.

    Parameters
    ----------
    node
        the rclpy node
    name
        parameter name
    default
        default value (its type fixes the parameter's type)
    description
        what it is, with its unit
    read_only
        whether it may change after start-up

    """
    desc = ParameterDescriptor(description=description, read_only=read_only)
    return node.declare_parameter(name, default, desc).value
