"""The Jazzy ``main()`` idiom of every node, written once."""
import os
import sys

import rclpy
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor

#: environment variable choosing the executor of the streaming nodes (see :func:`spin`)
EXECUTOR_ENV = 'OCR_EXECUTOR'
#: its values: rclpy's C++ events executor, or rclpy's Python single-threaded executor
EXECUTORS = ('events', 'single')


def default_executor():
    """
    Return the executor named by ``OCR_EXECUTOR``: ``events`` (default) or ``single``.

    ``events`` is rclpy's EventsExecutor (``rclpy.experimental``, C++): taking a message
    and running its callback costs ~230 us of CPU here against ~570 us with the Python
    SingleThreadedExecutor (2026-12-18, Skeleton3D at 120 Hz), and a recognizer that sees
    every body's frames on a shared topic spends 5-7 % of a core less (3 of 3 paired runs).
    ``single`` is the fallback should the experimental executor misbehave.

    Raises
    ------
    ValueError
        For any other value.

    """
    kind = os.environ.get(EXECUTOR_ENV, '').strip() or EXECUTORS[0]
    if kind not in EXECUTORS:
        raise ValueError(f'{EXECUTOR_ENV}={kind!r}: expected one of {", ".join(EXECUTORS)}')
    if kind == 'single':
        return SingleThreadedExecutor()
    from rclpy.experimental import EventsExecutor
    return EventsExecutor()


def _spin(executor):
    """Spin until shutdown."""
    if isinstance(executor, Executor):
        executor.spin()
        return
    # the events executor's own spin() kept a core busy with the Jazzy wheels of 2026-12
    # (95 % with one idle subscription); spin_once returns on every event and on shutdown
    while rclpy.ok():
        executor.spin_once(timeout_sec=0.5)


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
        (None = :func:`default_executor`)

    Raises
    ------
    SystemExit
        Status 2 when the node rejects its configuration (a ``ValueError`` while it is
        built, e.g. ``-p particles:=0``) or ``OCR_EXECUTOR`` names no executor: the message
        goes to stderr, without a traceback.

    """
    rclpy.init(args=args)
    node = None
    try:
        try:
            executor = (executor_factory or default_executor)()
            node = node_factory()
        except ValueError as exc:
            print('%s: invalid configuration: %s' % (os.path.basename(sys.argv[0]), exc),
                  file=sys.stderr)
            raise SystemExit(2) from None
        executor.add_node(node)
        _spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
