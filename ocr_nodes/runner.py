"""The Jazzy ``main()`` idiom of every node, written once."""
import rclpy
from rclpy.executors import ExternalShutdownException


def spin(node_factory, args=None, executor_factory=None):
    """
    Initialise rclpy, build the node, spin it until shutdown, and clean up.

    Parameters
    ----------
    node_factory
        callable returning the node (called after ``rclpy.init``)
    args
        command line arguments for ``rclpy.init`` (None = sys.argv)
    executor_factory
        callable returning the executor to spin in, called after ``rclpy.init``
        (None = the default single-threaded executor)

    """
    rclpy.init(args=args)
    node = None
    try:
        node = node_factory()
        if executor_factory is None:
            rclpy.spin(node)
        else:
            executor = executor_factory()
            executor.add_node(node)
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
