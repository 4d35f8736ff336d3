"""
Estimator node: fits cost-function weights of recorded actions (thesis ch. 3) as a service.

Service ``fit_cost_weights`` (ocr_msgs/srv/FitCostWeights): reads a rosbag2 (sqlite3 or
mcap) under ``bag_root`` with rosbags, selects the segment, runs inverse optimal control
(:func:`ocr_nodes.core.ioc.track.fit_track`: the movement of the window that ends nearest the
target, or the one the request names) and answers with the weights, the segment fitted, the
residuals of the optimality conditions and the cluster of the estimate. Requests are served
in a reentrant callback group on a multi-threaded executor, so a fit never blocks other
callbacks or other requests (fits that share solvers take turns: the core locks them), and
the service queue is deep enough that every request is answered. A bad request gets
``success=false`` and a message saying what is wrong, and the node never dies on a request.
``bag_root`` is read-only (a parameter client cannot widen what may be read); the subject
defaults, ``method`` and ``build_cluster_maps`` are checked and apply to the next request.
/diagnostics is ERROR when a request failed in the last period.

With ``scheduler`` set to the address of a Dask scheduler (``tcp://host:8786``) the fits run
on that cluster, through the engine of ``ocr fit-batch``
(:meth:`ocr_nodes.engine.cluster.DaskEngine.fit_one`): the node checks the request and the
path, a worker reads the bag (it must see ``bag_root`` under the same path) and fits it.

    ros2 run ocr_nodes estimator --ros-args -p bag_root:=/data/bags
"""
import os
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from ocr_msgs.srv import FitCostWeights
from ocr_nodes.core.files import bags
from ocr_nodes.core.ioc.defaults import (DEFAULT_MASS_KG, DEFAULT_METHOD, FIT_HEIGHT_M,
                                         METHODS)
from ocr_nodes.ros import conversions
from ocr_nodes.ros.params import NodeParameters, zero_or_at_least
from ocr_nodes.ros.runner import spin
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy


def _directory_refusal(path):
    if not os.path.isdir(path or os.getcwd()):
        return 'not an existing directory'
    return None


class EstimatorNode(Node):
    """ROS wrapper of the bag -> inverse-optimal-control fit."""

    def __init__(self, **kwargs):
        super().__init__('estimator', **kwargs)
        params = self.params = NodeParameters(self)
        # read-only: a parameter client must not be able to widen what may be read
        self.bag_root = params.declare('bag_root', os.getcwd(),
                                       'directory whose bags may be read; requests outside '
                                       'it, with "..", or through symbolic links out of it '
                                       'are refused', check=_directory_refusal, read_only=True)
        self.default_height = params.declare(
            'default_height', FIT_HEIGHT_M,
            'subject body height used when a request gives 0 (m); 0 = the height whose arm '
            'is as long as the tracked one', low=0.0, high=2.5,
            check=zero_or_at_least(0.5, 'm', 'the height of the tracked arm'),
            apply=lambda v: setattr(self, 'default_height', float(v)))
        self.default_mass = params.declare(
            'default_mass', DEFAULT_MASS_KG, 'subject body mass used when a request gives 0 '
            '(kg)', low=10.0, high=300.0,
            apply=lambda v: setattr(self, 'default_mass', float(v)))
        self.method = params.declare('method', DEFAULT_METHOD,
                                     'estimator: "ml" (best-fitting forward-optimal '
                                     'trajectory), "cubic" (stationarity of the forward '
                                     'solver\'s cubic family) or "kkt" (thesis eqs. 3.8-3.10)',
                                     choices=METHODS,
                                     apply=lambda v: setattr(self, 'method', v))
        self.default_topic = params.declare(
            'default_topic', '', 'Skeleton3D topic used when a request gives none',
            apply=lambda v: setattr(self, 'default_topic', v))
        self.build_maps = params.declare(
            'build_cluster_maps', False, 'when no cluster map applies to a fit (its subject, '
            'start and target), build one: a coarse weight sweep, cached (seconds the first '
            'time)', apply=lambda v: setattr(self, 'build_maps', bool(v)))
        self.diagnostics_period = params.declare('diagnostics_period', 1.0,
                                                 'period of /diagnostics messages (s)',
                                                 low=0.01, high=3600.0, read_only=True)
        self.scheduler = params.declare('scheduler', '',
                                        'Dask scheduler address (tcp://host:8786) whose '
                                        'workers run the fits; "" = fit in this node',
                                        read_only=True)
        params.start()
        self.engine = None
        if self.scheduler:
            self._connect_engine()
        self.lock = threading.Lock()
        self.stats = {'requests': 0, 'succeeded': 0, 'failed': 0, 'in_progress': 0,
                      'last_fit_ms': 0.0, 'last_error': ''}
        self.reported = dict(self.stats)
        # a deep request queue: requests wait for a fit slot instead of being dropped
        self.create_service(FitCostWeights, 'fit_cost_weights', self.on_fit,
                            qos_profile=QoSProfile(depth=1000,
                                                   history=HistoryPolicy.KEEP_LAST,
                                                   reliability=ReliabilityPolicy.RELIABLE),
                            callback_group=ReentrantCallbackGroup())
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_timer(self.diagnostics_period, self.publish_diagnostics,
                          callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(f'fit_cost_weights ready; bag_root={self.bag_root}')

    def fit(self, request):
        """Run one fit; return a FitCostWeights.Response (never raises)."""
        t0 = time.perf_counter()
        try:
            from ocr_nodes.core.ioc.fit import FitError
            from ocr_nodes.core.ioc.track import fit_track, parse_movement
        except ImportError as exc:  # a broken install, reported instead of crashing
            return conversions.fit_failure(f'estimator unavailable: {exc}')
        try:
            path = bags.resolve_inside(self.bag_root, request.bag_path)
            action = request.action.strip().lower()
            if action not in ('reach', 'punch'):
                raise FitError(f'unknown action {request.action!r} (use "reach" or "punch")')
            track = bags.read_skeleton_bag(
                path, topic=request.topic or self.default_topic or None,
                body_id=request.body_id or None)
            movement = parse_movement(request.movement)
            # fits that share solvers run one at a time (the core locks them)
            result = fit_track(
                track, action=action, target=conversions.point_to_array(request.target),
                height=request.height or self.default_height or None,
                mass=request.mass or self.default_mass,
                start=request.start_time, end=request.end_time, movement=movement,
                method=self.method, build_map=self.build_maps)
        except (bags.BagError, FitError, ValueError) as exc:
            return conversions.fit_failure(str(exc))
        except Exception as exc:  # never let a request take the node down
            self.get_logger().error(f'fit failed unexpectedly: {exc!r}')
            return conversions.fit_failure(f'internal error: {exc!r}')
        response = conversions.fit_result_to_response(result)
        response.fit_ms = (time.perf_counter() - t0) * 1e3
        return response

    def _connect_engine(self):
        """Connect to the ``scheduler``; from then on every request is fitted there."""
        from ocr_nodes.engine.cluster import DaskEngine, EngineError
        try:
            self.engine = DaskEngine(scheduler=self.scheduler).__enter__()
        except EngineError as exc:
            raise ValueError(f'scheduler {self.scheduler!r}: {exc}') from None
        self.fit = self.fit_on_cluster
        self.get_logger().info(f'fits run on {self.engine.description}')

    def fit_on_cluster(self, request):
        """Run one fit on the Dask cluster; return a FitCostWeights.Response (never raises)."""
        t0 = time.perf_counter()
        try:
            path = bags.resolve_inside(self.bag_root, request.bag_path)
        except bags.BagError as exc:
            return conversions.fit_failure(str(exc))
        action = request.action.strip().lower()
        p = request.target
        row = {'row': 0, 'bag': request.bag_path, 'bag_path': str(path), 'action': action,
               'target_x': p.x, 'target_y': None if action == 'punch' else p.y,
               'target_z': p.z, 'topic': request.topic or self.default_topic or None,
               'body_id': request.body_id or None,
               'height': request.height or self.default_height,
               'mass': request.mass or self.default_mass,
               'start': request.start_time, 'end': request.end_time, 'method': self.method,
               'movement': request.movement or None}
        response = conversions.fit_row_to_response(self.engine.fit_one(row)[0])
        response.fit_ms = (time.perf_counter() - t0) * 1e3
        return response

    def destroy_node(self):
        """Disconnect from the cluster, then destroy the node."""
        if self.engine is not None:
            self.engine.close()
            self.engine = None
        super().destroy_node()

    def on_fit(self, request, response):
        """Serve one request (runs in the reentrant group, concurrently with others)."""
        with self.lock:
            self.stats['requests'] += 1
            self.stats['in_progress'] += 1
        out = self.fit(request)
        with self.lock:
            self.stats['in_progress'] -= 1
            self.stats['succeeded' if out.success else 'failed'] += 1
            self.stats['last_fit_ms'] = out.fit_ms
            if not out.success:
                self.stats['last_error'] = out.message
        text = f'fit {request.bag_path!r} [{request.action}]: {out.message}'
        # one call site per severity: rclpy refuses to change a call site's severity
        if out.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        return out

    def publish_diagnostics(self):
        """
        Publish request counters and the last fit time on /diagnostics.

        ERROR when a request failed (or was refused) since the previous report, with the
        counts of the period and in all; OK otherwise.
        """
        with self.lock:
            stats = dict(self.stats)
        failed = stats['failed'] - self.reported['failed']
        done = failed + stats['succeeded'] - self.reported['succeeded']
        self.reported = stats
        values = dict(stats, period_requests=done, period_failed=failed)
        message = f"{stats['succeeded']} fits, {stats['failed']} refused"
        level = 'OK'
        if failed:
            level = 'ERROR'
            message = (f'{failed} of {done} requests failed in the last '
                       f'{self.diagnostics_period:g} s (last: {stats["last_error"]}); '
                       + message)
        self.diag_pub.publish(conversions.diagnostics(self, [conversions.diagnostic_status(
            self, 'estimator: fit_cost_weights', values, level, message)]))


def main(args=None):
    """Entry point of ``ros2 run ocr_nodes estimator``."""
    # fits run in a reentrant group: several at once, never blocking other callbacks
    spin(EstimatorNode, args=args,
         executor_factory=lambda: MultiThreadedExecutor(num_threads=4))


if __name__ == '__main__':
    main()
