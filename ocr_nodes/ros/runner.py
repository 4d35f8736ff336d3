"""The Jazzy ``main()`` idiom of every node, written once."""
import os
import sys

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

    Raises
    ------
    SystemExit
        Status 2 when the node rejects its configuration (a ``ValueError`` while it is
        built, e.g. ``-p particles:=0``): the message goes to stderr, without a traceback.

    """
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = node_factory()
        except ValueError as exc:
            print('%s: invalid configuration: %s' % (os.path.basename(sys.argv[0]), exc),
                  file=sys.stderr)
            raise SystemExit(2) from None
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
