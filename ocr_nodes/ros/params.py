"""
Node configuration shared by the nodes: parameter declaration, input QoS, topic names.

Parameters are declared with descriptors (units stated); the tracker input's QoS is
itself configured by parameters; per-body topics are named from the body id.
"""
import re

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.qos import HistoryPolicy, qos_profile_sensor_data, QoSProfile, ReliabilityPolicy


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


def input_qos(node):
    """
    Declare the input QoS parameters and return the QoS of the tracker input.

    Sensor-data QoS (best effort, depth 5) for live streams; ``input_reliable`` with a large
    ``input_queue_depth`` replays bags without loss.

    Parameters
    ----------
    node
        the rclpy node; ``input_queue_depth`` and ``input_reliable`` are declared on it

    Returns
    -------
    rclpy.qos.QoSProfile
        ``qos_profile_sensor_data`` itself when the parameters keep its values, otherwise
        a keep-last profile of that depth, reliable or best effort.

    """
    depth = declare(node, 'input_queue_depth', 5,
                    'skeleton subscription depth (large + input_reliable for replay)')
    reliable = declare(node, 'input_reliable', False,
                       'reliable skeleton subscription (replay without loss) instead '
                       'of best-effort sensor-data QoS')
    if not reliable and depth == qos_profile_sensor_data.depth:
        return qos_profile_sensor_data
    return QoSProfile(depth=int(depth), history=HistoryPolicy.KEEP_LAST,
                      reliability=(ReliabilityPolicy.RELIABLE if reliable
                                   else ReliabilityPolicy.BEST_EFFORT))


def topic_safe(body_id):
    """
    Return ``body_id`` made safe for a topic name component.

    Parameters
    ----------
    body_id : str
        the tracker's body id

    Returns
    -------
    str
        every character outside ``[A-Za-z0-9_]`` replaced by ``_`` (``'unnamed'`` when
        empty), with ``b`` put in front of a leading digit.

    """
    safe = re.sub(r'[^A-Za-z0-9_]', '_', body_id) or 'unnamed'
    return safe if not safe[0].isdigit() else 'b' + safe
