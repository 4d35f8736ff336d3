"""Parameter declaration with descriptors (units stated), shared by the nodes."""
from rcl_interfaces.msg import ParameterDescriptor


def declare(node, name, default, description, read_only=False, any_type=False):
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
    any_type
        accept a value of any type (e.g. ``-p body_id:=0``, an integer on the command
        line, for a string parameter); the caller converts it

    """
    desc = ParameterDescriptor(description=description, read_only=read_only,
                               dynamic_typing=bool(any_type))
    return node.declare_parameter(name, default, desc).value
