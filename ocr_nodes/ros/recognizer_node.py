"""
Recognizer node: online posteriors over cost-function primitives, one filter per body.

Subscribes ``skeleton`` (ocr_msgs/Skeleton3D). Each frame is validated and reduced to the
hand position relative to the shoulder in the body frame (the same online path as
``skeleton_ingest``, :mod:`ocr_nodes.core.tracking.ingest`), which is the observation y_k of the
IMM-style auxiliary particle filter of thesis sec. 4.2
(:class:`ocr_nodes.core.recognition.recognizer.Recognizer`); frames that arrive without a usable
arm are prediction-only steps. Publishes

* ``mode_posterior`` (ocr_msgs/ModePosterior, reliable): every observation of every body;
* ``humans/bodies/<body_id>/estimated_joint_states`` (sensor_msgs/JointState): the state
  estimate of eq. (4.10);
* ``recognizer/markers`` (visualization_msgs/MarkerArray): the primitives' targets coloured
  by their posterior and the hand path predicted under the most probable mode;
* ``/diagnostics``: step time, ESS, solver fallbacks, frames rejected, per body.

    ros2 run ocr_nodes recognizer --ros-args --params-file config/recognizer.yaml
"""
from collections import deque
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from ocr_msgs.msg import ModePosterior, Skeleton3D
from ocr_nodes.core.blas import limit_process
from ocr_nodes.core.recognition.primitives import default_library_path, load_library
from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
from ocr_nodes.core.tracking.ingest import arm_joint_names, ArmIngest, body_seed
from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig
from ocr_nodes.ros import conversions
from ocr_nodes.ros.params import declare, input_qos, topic_safe
from ocr_nodes.ros.runner import spin
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray


class RecognizerNode(Node):
    """Thin ROS layer over one :class:`Recognizer` per tracked body."""

    def __init__(self, **kwargs):
        super().__init__('recognizer', **kwargs)
        # the filter's defaults are RecognizerConfig's; 0 stands for its None (library value)
        defaults = RecognizerConfig()
        path = declare(self, 'primitives_file', '',
                       'primitive library YAML; empty = the shipped config/primitives.yaml')
        self.particles = declare(self, 'particles', defaults.n_particles,
                                 'particles per body (N_s)')
        self.seed = declare(self, 'seed', 0, 'random seed (each body: seed + crc32(body_id))')
        obs_std = declare(self, 'obs_std', defaults.obs_std_m,
                          'hand observation noise per axis, Sigma_n = obs_std^2 I (m)')
        std_q = declare(self, 'process_std_q', defaults.process_std_q,
                        'joint-angle process noise sigma_q (rad per sqrt(s))')
        std_qd = declare(self, 'process_std_qd', defaults.process_std_qd,
                         'joint-velocity process noise sigma_qd (rad/s per sqrt(s))')
        tau = declare(self, 'mean_dwell_steps', 0.0,
                      'tau of eq. (4.2), steps at the library step_rate_hz; 0 = library value')
        height = declare(self, 'height', 0.0, 'subject body height (m); 0 = library default')
        mass = declare(self, 'mass', 0.0, 'subject body mass (kg); 0 = library default')
        rate = declare(self, 'nominal_rate', defaults.nominal_rate_hz,
                       'frame rate assumed for the first step of a body (Hz)')
        self.body_filter = str(declare(self, 'body_id', '',
                                       'only this body (one recognizer process per body); '
                                       'empty = every body on the topic; numbers are '
                                       'taken as the id text (body_id:=0 is "0")',
                                       any_type=True))
        self.max_bodies = declare(self, 'max_bodies', 4, 'bodies tracked at once')
        self.side = declare(self, 'side', 'r', 'arm modelled: "r" or "l"')
        self.body_timeout = declare(self, 'body_timeout', 5.0,
                                    'a body unseen this long is dropped (s)')
        min_interval = declare(self, 'min_interval', 0.01,
                               'frames of a body closer than this are dropped as bursts (s)')
        period = declare(self, 'diagnostics_period', 1.0, 'period of /diagnostics (s)')
        self.library = load_library(path or default_library_path())
        self.config = RecognizerConfig(
            n_particles=int(self.particles), obs_std_m=obs_std, process_std_q=std_q,
            process_std_qd=std_qd, mean_dwell_steps=tau or None, height_m=height or None,
            mass_kg=mass or None, nominal_rate_hz=rate)
        t0 = time.perf_counter()
        prototype = Recognizer(self.library, self.config, np.random.default_rng(self.seed))
        self.arm, self.ocps = prototype.arm, prototype.ocps
        self.get_logger().info(
            f'{self.library.n_modes} primitives {list(self.library.mode_names)}, '
            f'{self.particles} particles; solvers built in '
            f'{time.perf_counter() - t0:.1f} s')
        s = self.side
        self.gate = FrameGate(GateConfig(required=(f'{s}_shoulder', f'{s}_elbow', f'{s}_hand'),
                                         min_interval_s=min_interval))
        self.ingest = ArmIngest(side=s)
        self.bodies = {}
        self.stats = {}
        self.create_subscription(Skeleton3D, 'skeleton', self.on_skeleton, input_qos(self))
        self.post_pub = self.create_publisher(ModePosterior, 'mode_posterior', 100)
        self.marker_pub = self.create_publisher(MarkerArray, 'recognizer/markers', 10)
        self.state_pubs = {}
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.period = float(period)
        self.last_housekeeping = time.monotonic()
        self.create_timer(period, self.housekeeping)

    def recognizer_for(self, body_id):
        """Return the body's recognizer, creating it (sharing the built solvers)."""
        if body_id not in self.bodies:
            if len(self.bodies) >= self.max_bodies:
                return None
            rng = np.random.default_rng(body_seed(self.seed, body_id))
            self.bodies[body_id] = Recognizer(self.library, self.config, rng,
                                              arm=self.arm, ocps=self.ocps)
            self.stats[body_id] = {'steps': 0, 'prediction_only': 0, 'reinitialised': 0,
                                   'step_ms': deque(maxlen=300), 'ess': 0.0,
                                   'fallback': 0.0, 'seen': time.monotonic()}
            self.state_pubs[body_id] = self.create_publisher(
                JointState, f'humans/bodies/{topic_safe(body_id)}/estimated_joint_states', 10)
            self.get_logger().info(f'tracking body {body_id!r}')
        return self.bodies[body_id]

    def on_skeleton(self, msg):
        """Handle one Skeleton3D message: validate, reduce to y_k, step the body's filter."""
        body_id, stamp, frame_id, names, positions, conf = conversions.skeleton_fields(msg)
        if self.body_filter and body_id != self.body_filter:
            return
        frame, why = self.gate.accept(body_id, stamp, frame_id, names, positions, conf)
        y = None
        if frame is not None:
            sample = self.ingest.process(frame)
            y = None if sample is None else sample.hand
        elif why != 'missing_joint' or body_id not in self.bodies:
            return  # malformed, stale or burst: nothing to step on
        rec = self.recognizer_for(body_id)
        if rec is None:
            self.gate.counts['too_many_bodies'] += 1
            return
        try:
            result = rec.step(stamp, y)
        except ValueError as exc:
            self.gate.counts['step_refused'] += 1
            self.get_logger().warning(f'body {body_id!r}: {exc}', throttle_duration_sec=5.0)
            return
        except Exception as exc:  # a filter fault must not take the node (and all bodies) down
            self.gate.counts['step_error'] += 1
            self.get_logger().error(f'body {body_id!r}: filter step failed ({exc!r}); '
                                    'the body is re-initialised', throttle_duration_sec=5.0)
            rec.reset()
            return
        self.publish(body_id, msg.header.stamp, rec, result)

    def publish(self, body_id, stamp, rec, result):
        """Publish the posterior, the state estimate and the RViz markers of one step."""
        header = Header(stamp=stamp,  # the input's stamp, passed through exactly
                        frame_id=f'{body_id}/{self.side}_shoulder')
        self.post_pub.publish(conversions.mode_posterior(
            header, body_id, list(rec.mode_names), result, self.particles))
        nq = rec.arm.nq
        x = np.asarray(result.state_estimate)
        names = arm_joint_names(self.side) if nq == 4 else ('shoulder', 'elbow')
        self.state_pubs[body_id].publish(
            conversions.joint_state(header, names, x[:nq], x[nq:]))
        self.marker_pub.publish(conversions.posterior_markers(
            header, body_id, rec.library.primitives, result))
        st = self.stats[body_id]
        st['seen'] = time.monotonic()
        st['steps'] += 1
        st['prediction_only'] += int(result.prediction_only)
        st['reinitialised'] += int(result.reinitialised)
        st['step_ms'].append(result.step_time_ms)
        st['ess'] = result.ess
        st['fallback'] = result.exact_fallback_share

    def housekeeping(self):
        """
        Drop bodies that left; publish per-body step statistics on /diagnostics.

        ``body_timeout`` counts the time this node ran: a run of this timer more than a
        period late means the process (or the machine) stalled, and frames that arrived
        meanwhile may still wait in the queue, so the stall is not held against the bodies
        (a stall longer than the timeout must not drop and re-initialise every body).
        """
        now = time.monotonic()
        stalled = now - self.last_housekeeping - self.period
        self.last_housekeeping = now
        if stalled > self.period:
            for st in self.stats.values():
                st['seen'] += stalled
        for body_id in list(self.bodies):
            if now - self.stats[body_id]['seen'] > self.body_timeout:
                del self.bodies[body_id], self.stats[body_id]
                self.gate.forget(body_id)
                self.ingest.forget(body_id)
                self.destroy_publisher(self.state_pubs.pop(body_id))
                self.get_logger().info(f'body {body_id!r} left')
        arr = DiagnosticArray(header=Header(stamp=self.get_clock().now().to_msg()))
        for body_id, st in self.stats.items():
            ms = np.asarray(st['step_ms']) if st['step_ms'] else np.zeros(1)
            values = {'steps': st['steps'], 'prediction_only': st['prediction_only'],
                      'reinitialised': st['reinitialised'],
                      'step_ms_median': f'{np.median(ms):.2f}',
                      'step_ms_p99': f'{np.percentile(ms, 99):.2f}',
                      'ess': f"{st['ess']:.1f}", 'exact_fallback_share': st['fallback'],
                      'particles': self.particles}
            arr.status += conversions.diagnostics(
                self, f'recognizer: body {body_id}', values,
                message=f"{st['steps']} steps").status
        arr.status += conversions.diagnostics(
            self, 'recognizer: frames', dict(self.gate.counts),
            message=f'{len(self.bodies)} bodies').status
        self.diag_pub.publish(arr)


def main(args=None):
    """Entry point of ``ros2 run ocr_nodes recognizer``."""
    limit_process()   # one core per recognizer: no BLAS threads on the second
    spin(RecognizerNode, args=args)


if __name__ == '__main__':
    main()
