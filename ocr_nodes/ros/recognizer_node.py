"""
Recognizer node: online posteriors over cost-function primitives, one filter per body.

Subscribes ``skeleton`` (ocr_msgs/Skeleton3D). Each frame is validated and reduced to the
hand position relative to the shoulder in the body frame (the same online path as
``skeleton_ingest``, :mod:`ocr_nodes.core.tracking.ingest`), which is the observation y_k of the
IMM-style auxiliary particle filter of thesis sec. 4.2
(:class:`ocr_nodes.core.recognition.recognizer.Recognizer`); frames that arrive without a usable
arm are prediction-only steps, if their stamp is on the body's clock (after its last
step: a prediction-only posterior is never stamped before the last accepted frame). A frame
far from the body's clock is rejected; when the body's stream jumps (a looped bag), the
body restarts (:class:`ocr_nodes.core.tracking.skeleton.FrameGate`). Publishes

* ``mode_posterior`` (ocr_msgs/ModePosterior, reliable): every step of every body (one per
  frame while the node keeps up; a folded step is stamped with its last frame);
* ``humans/bodies/<name>/estimated_joint_states`` (sensor_msgs/JointState): the state
  estimate of eq. (4.10), ``<name>`` the body id made topic-safe
  (:func:`ocr_nodes.ros.params.topic_safe`); the publisher is destroyed when the body leaves;
* ``recognizer/markers`` (visualization_msgs/MarkerArray): the primitives' targets coloured
  by their posterior and the hand path predicted under the most probable mode, in the
  input's frame (the tracker's ``header.frame_id``), namespace ``ocr/<name>``, living a few
  frames; a DELETEALL of the namespace when the body leaves;
* ``/diagnostics``: per body step time, ESS, solver fallbacks, frames rejected (WARN above
  5 % over the last period), overruns (a step longer than the interval its frames span),
  frames received, stepped, folded, pending and dropped, observations per step, the
  particles in use (WARN while the governor has reduced them) and failed steps or dropped
  frames (ERROR); the frame counts of all bodies (WARN when ``max_bodies`` refused one).

Real time (:mod:`ocr_nodes.core.recognition.realtime`): the executor's thread only takes
frames off DDS and queues them; a stepping thread admits them per body, and each step
takes every frame of its body that
waited (up to ``max_fold``) and folds them into one filter step
(:meth:`Recognizer.step_frames`: one prediction over the interval, every observation in the
likelihood), so a slow step lowers the step rate, never the evidence; one posterior is
published per step, stamped with its last frame. When even the folded steps fall behind,
the body's particles are reduced (down to ``min_particles``, restored with hysteresis) and
/diagnostics says so. Frames are dropped only when a body's queue overflows
(``BACKLOG_FOLDS`` x ``max_fold`` frames, or ``input_queue_depth`` if larger), counted and
reported as ERROR.

    ros2 run ocr_nodes recognizer --ros-args --params-file config/recognizer.yaml
"""
from collections import deque
from dataclasses import replace
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from ocr_msgs.msg import ModePosterior, Skeleton3D
from ocr_nodes.core.blas import limit_process
from ocr_nodes.core.model.human_description import (DEFAULT_JOINT_NAMING,
                                                    human_description_joint_names,
                                                    JOINT_NAMINGS, to_human_description)
from ocr_nodes.core.recognition.filter import LIKELIHOODS, MODE_PROPOSALS
from ocr_nodes.core.recognition.primitives import default_library_path, load_library
from ocr_nodes.core.recognition.realtime import ParticleGovernor
from ocr_nodes.core.recognition.recognizer import PLAN_PATHS, Recognizer, RecognizerConfig
from ocr_nodes.core.tracking.ingest import arm_joint_names, ArmIngest, body_seed
from ocr_nodes.core.tracking.skeleton import FrameGate, GateConfig
from ocr_nodes.ros import conversions
from ocr_nodes.ros.bodies import BodyTopics, frames_verdict, worst
from ocr_nodes.ros.params import (input_qos, NodeParameters, printable_id,
                                  RECOGNIZER_INPUT_QUEUE_DEPTH, zero_or_at_least)
from ocr_nodes.ros.runner import spin
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Header
from visualization_msgs.msg import MarkerArray

#: RViz markers live this many frame intervals of their body
MARKER_LIFETIME_FRAMES = 3
#: a body's queue holds at least this many folds of frames before the oldest are dropped
#: (counted and reported as ERROR on /diagnostics; the particle governor acts long before:
#: 400 frames are 3.3 s at 120 Hz, time for it to cut 1000 particles to 200 on a busy host)
BACKLOG_FOLDS = 50
#: filter settings that apply at run time (every body's filter restarts with them):
#: parameter -> RecognizerConfig field
FILTER_PARAMETERS = {'particles': 'n_particles', 'obs_std': 'obs_std_m',
                     'process_std_q': 'process_std_q', 'process_std_qd': 'process_std_qd',
                     'mean_dwell_steps': 'mean_dwell_steps', 'nominal_rate': 'nominal_rate_hz',
                     'likelihood': 'likelihood', 'mode_proposal': 'mode_proposal',
                     'velocity_window': 'velocity_window_s'}


def _dwell_refusal(value):
    if value != 0.0 and not value > 1.0:
        return 'tau must be 0 (the library value) or > 1 step'
    return None


class RecognizerNode(Node):
    """Thin ROS layer over one :class:`Recognizer` per tracked body."""

    def __init__(self, **kwargs):
        super().__init__('recognizer', **kwargs)
        # the filter's defaults are RecognizerConfig's; 0 stands for its None (library value)
        defaults = RecognizerConfig()
        gate = GateConfig()
        self.params = params = NodeParameters(self)
        path = params.declare('primitives_file', '', 'primitive library YAML; empty = the '
                              'shipped config/primitives.yaml', read_only=True)
        self.particles = params.declare('particles', defaults.n_particles,
                                        'particles per body (N_s)', low=1, high=1_000_000,
                                        apply=self._filter_setter('particles'))
        self.seed = params.declare('seed', 0, 'random seed (each body: seed + crc32(body_id))',
                                   low=0, high=2 ** 62, read_only=True)
        obs_std = params.declare('obs_std', defaults.obs_std_m,
                                 'hand observation noise per axis, Sigma_n = obs_std^2 I (m)',
                                 low=1e-4, high=10.0, apply=self._filter_setter('obs_std'))
        likelihood = params.declare('likelihood', defaults.likelihood,
                                    "p(y | x) of eq. (4.7): 'mixture' (Gaussian + uniform "
                                    "outliers), 'student_t' (multivariate t, 4 degrees of "
                                    "freedom) or 'gaussian'; ocr fit-noise ranks them",
                                    choices=LIKELIHOODS,
                                    apply=self._filter_setter('likelihood'))
        window = params.declare('velocity_window', defaults.velocity_window_s,
                                "observe the hand's mean velocity over this window of tracked "
                                'frames beside its position (s); 0 = the position only',
                                low=0.0, high=10.0, apply=self._filter_setter('velocity_window'))
        proposal = params.declare('mode_proposal', defaults.mode_proposal,
                                  "the filter's next modes: 'prior' (drawn from the switching "
                                  "chain, sec. 4.2) or 'all' (every mode of every particle "
                                  'predicted, the pairs resampled with the observation; K '
                                  'times the solves of a step)', choices=MODE_PROPOSALS,
                                  apply=self._filter_setter('mode_proposal'))
        std_q = params.declare('process_std_q', defaults.process_std_q,
                               'joint-angle process noise sigma_q (rad per sqrt(s))',
                               low=1e-6, high=100.0, apply=self._filter_setter('process_std_q'))
        std_qd = params.declare('process_std_qd', defaults.process_std_qd,
                                'joint-velocity process noise sigma_qd (rad/s per sqrt(s))',
                                low=1e-6, high=1000.0,
                                apply=self._filter_setter('process_std_qd'))
        tau = params.declare('mean_dwell_steps', 0.0,
                             'tau of eq. (4.2), steps at the library step_rate_hz; 0 = library '
                             'value', low=0.0, high=1e9, check=_dwell_refusal,
                             apply=self._filter_setter('mean_dwell_steps'))
        height = params.declare('height', 0.0, 'subject body height (m); 0 = library default',
                                low=0.0, high=3.0, check=zero_or_at_least(0.5, 'm'),
                                read_only=True)
        mass = params.declare('mass', 0.0, 'subject body mass (kg); 0 = library default',
                              low=0.0, high=500.0, check=zero_or_at_least(10.0, 'kg'),
                              read_only=True)
        rate = params.declare('nominal_rate', defaults.nominal_rate_hz,
                              'frame rate assumed for the first step of a body (Hz)',
                              low=0.1, high=10000.0, apply=self._filter_setter('nominal_rate'))
        rest_mode = params.declare('rest_mode', defaults.rest_mode,
                                   'append the rest mode (a reach back to the relaxed stance) '
                                   "to the library's modes", read_only=True)
        plan_path = params.declare('plan_path', defaults.plan_path,
                                   "family of the receding-horizon plans: 'joint' (the "
                                   "joints' cubics), 'hand' (the hand's and the elbow "
                                   "swivel's: straight hand paths; ~10x the step cost), "
                                   "'auto' (each mode the family of its cheaper plan from "
                                   "rest) or 'both' (each mode on both families, summed)",
                                   choices=PLAN_PATHS, read_only=True)
        threads = params.declare('solver_threads', defaults.solver_threads,
                                 'threads of the chord solves of a step: wall time, not CPU '
                                 'time; > 1 only for one body per process on free cores',
                                 low=1, high=64, read_only=True)
        self.body_filter = str(params.declare('body_id', '',
                                              'only this body (one recognizer process per '
                                              'body); empty = every body on the topic; '
                                              'numbers are taken as the id text (body_id:=0 '
                                              'is "0")', any_type=True, read_only=True))
        max_bodies = params.declare('max_bodies', 4, 'bodies tracked at once; frames of more '
                                    'are refused', low=1, high=1000,
                                    apply=self._gate_setter('max_bodies'))
        self.side = params.declare('side', 'r', 'arm modelled: "r" or "l"', choices=('r', 'l'),
                                   read_only=True)
        self.body_timeout = params.declare(
            'body_timeout', 5.0, 'a body unseen this long (while the node runs) is dropped (s)',
            low=0.05, high=86400.0, apply=lambda v: setattr(self, 'body_timeout', float(v)))
        min_interval = params.declare(
            'min_interval', 0.003, 'frames of a body closer than this are dropped as bursts '
            '(s; 120 Hz trackers send a frame every 8.3 ms)',
            low=0.0, high=60.0, apply=self._gate_setter('min_interval_s'))
        max_jump = params.declare(
            'max_clock_jump', gate.max_clock_jump_s,
            "a frame further than this from its body's clock is rejected; frames that "
            'follow it restart the body (s)', low=0.01, high=1e9,
            apply=self._gate_setter('max_clock_jump_s'))
        self.joint_naming = params.declare(
            'joint_naming', DEFAULT_JOINT_NAMING, 'joint names of estimated_joint_states: '
            '"model" (r_shoulder_z, ..., with velocities) or "ros4hri" (human_description: '
            'r_y_shoulder_<id>, ...; positions only)', choices=JOINT_NAMINGS,
            check=self._naming_refusal, apply=lambda v: setattr(self, 'joint_naming', v))
        self.max_fold = params.declare(
            'max_fold', defaults.max_fold_frames, 'most frames of a body folded into one '
            'filter step when frames arrive while a step runs (all enter the likelihood); '
            '1 = one step per frame', low=1, high=1000,
            apply=lambda v: self._set_budget(max_fold=int(v)))
        self.min_particles = params.declare(
            'min_particles', defaults.min_particles, 'particles a body is reduced to at '
            'most when folded steps cannot keep up (reported as WARN on /diagnostics); '
            '>= particles = never reduced', low=1, high=1_000_000,
            apply=lambda v: self._set_budget(min_particles=int(v)))
        self.period = float(params.declare('diagnostics_period', 1.0,
                                           'period of /diagnostics (s)', low=0.01,
                                           high=3600.0, read_only=True))
        qos = input_qos(params, RECOGNIZER_INPUT_QUEUE_DEPTH)
        self.queue_depth = int(qos.depth)
        self.library = load_library(path or default_library_path())
        params.start()
        self.config = RecognizerConfig(
            n_particles=int(self.particles), obs_std_m=obs_std, process_std_q=std_q,
            process_std_qd=std_qd, mean_dwell_steps=tau or None, height_m=height or None,
            mass_kg=mass or None, nominal_rate_hz=rate, rest_mode=bool(rest_mode),
            likelihood=str(likelihood), mode_proposal=str(proposal),
            velocity_window_s=float(window), plan_path=str(plan_path),
            solver_threads=int(threads))
        t0 = time.perf_counter()
        prototype = Recognizer(self.library, self.config, np.random.default_rng(self.seed))
        self.arm, self.ocps = prototype.arm, prototype.ocps
        # the modes' families of plans: only the filter's parameters change at run time
        self.mode_families = prototype.mode_families
        # the first body gets this one (building a filter takes its nominal plans: with one
        # recognizer per body, none is built while the body's first frames wait)
        self.spare = prototype
        self.get_logger().info(
            f'{prototype.n_modes} modes {list(prototype.mode_names)}, '
            f'{self.particles} particles; solvers built in '
            f'{time.perf_counter() - t0:.1f} s')
        s = self.side
        self.gate = FrameGate(replace(
            gate, required=(f'{s}_shoulder', f'{s}_elbow', f'{s}_hand'),
            min_interval_s=min_interval, max_clock_jump_s=max_jump, max_bodies=max_bodies))
        self.ingest = ArmIngest(side=s)
        self.bodies = {}
        self.stats = {}
        self.pending = {}        # body id -> deque of admitted frames not yet stepped
        self.governors = {}      # body id -> ParticleGovernor
        self.inbox = deque()     # messages received, not yet admitted (executor -> stepper)
        # the executor's thread only takes frames off DDS (and runs the timer and the
        # parameter callbacks); a stepping thread admits and steps them, so frames are taken
        # while a step runs and the next step folds them in. ``lock`` guards the bodies.
        self.lock = threading.RLock()
        self.wakeup = threading.Event()
        self.stopping = False
        # raw: the executor's thread neither deserializes a frame nor, with body_id set,
        # looks at more than the id of another body's frame
        self.create_subscription(Skeleton3D, 'skeleton', self.receive, qos, raw=True)
        self.stepper = threading.Thread(target=self._stepping, name='recognizer_steps',
                                        daemon=True)
        self.stepper.start()
        self.post_pub = self.create_publisher(ModePosterior, 'mode_posterior', 100)
        self.marker_pub = self.create_publisher(MarkerArray, 'recognizer/markers', 10)
        self.topics = BodyTopics(self, [('state', JointState, 'estimated_joint_states', 10)])
        self.diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.last_housekeeping = time.monotonic()
        self.create_timer(self.period, self.housekeeping)

    def _naming_refusal(self, value):
        library = getattr(self, 'library', None)
        if value == 'ros4hri' and library is not None and library.arm != '3d':
            return 'the human_description joints need the 3d arm library'
        return None

    def _filter_setter(self, name):
        def apply(value):
            with self.lock:
                self._apply_filter(name, value)
        return apply

    def _apply_filter(self, name, value):
        if name == 'particles':
            self.particles = int(value)
        field = FILTER_PARAMETERS[name]
        value = (value or None) if name == 'mean_dwell_steps' else value
        self.config = replace(self.config, **{field: value})
        for body_id in self.bodies:          # the filters restart with the new settings
            self.bodies[body_id] = self._new_recognizer(body_id)
            self.governors[body_id] = self._new_governor()
            self.stats[body_id]['restart'] = True

    def _gate_setter(self, field):
        def apply(value):
            with self.lock:
                self.gate.config = replace(self.gate.config, **{field: value})
        return apply

    def _new_recognizer(self, body_id):
        rng = np.random.default_rng(body_seed(self.seed, body_id))
        spare, self.spare = self.spare, None
        if spare is not None and spare.config == self.config:
            spare.rng = spare.filter.rng = rng
            spare.reset()
            return spare
        return Recognizer(self.library, self.config, rng, arm=self.arm, ocps=self.ocps,
                          mode_families=self.mode_families)

    def recognizer_for(self, body_id):
        """Return the body's recognizer, creating it (sharing the built solvers)."""
        if body_id not in self.bodies:
            self.bodies[body_id] = self._new_recognizer(body_id)
            self.stats[body_id] = {
                'steps': 0, 'prediction_only': 0, 'reinitialised': 0, 'restarts': 0,
                'step_ms': deque(maxlen=300), 'ess': 0.0, 'fallback': 0.0,
                'seen': time.monotonic(), 'last_t': None, 'sample': None, 'frame_id': '',
                'overruns': 0, 'period_overruns': 0, 'period_steps': 0, 'errors': 0,
                'period_errors': 0, 'restart': False, 'received': 0, 'frames': 0,
                'observations': 0, 'folded': 0, 'dropped': 0, 'period_frames_stepped': 0,
                'period_dropped': 0, 'max_frames_per_step': 0, 'interval': None}
            self.governors[body_id] = self._new_governor()
            self.get_logger().info(f'tracking body {printable_id(body_id)}')
        return self.bodies[body_id]

    def _set_budget(self, **changes):
        """Apply a new max_fold / min_particles to every body's governor (run time)."""
        with self.lock:
            self._apply_budget(changes)

    def _apply_budget(self, changes):
        if 'max_fold' in changes:
            self.max_fold = changes['max_fold']
        if 'min_particles' in changes:
            self.min_particles = changes['min_particles']
        for body_id, rec in self.bodies.items():
            self.governors[body_id] = self._new_governor()
            rec.resize(self.particles)

    def _new_governor(self):
        return ParticleGovernor(full=int(self.particles), minimum=int(self.min_particles),
                                max_fold=int(self.max_fold))

    def receive(self, raw):
        """Subscription callback: queue the serialized frame and wake the stepping thread."""
        if self.body_filter:
            body_id = conversions.serialized_body_id(raw)
            if body_id is not None and body_id != self.body_filter:
                return      # another process's body (one recognizer per body)
        self.inbox.append(raw)
        self.wakeup.set()

    def _stepping(self):
        """Body of the stepping thread: a round of steps whenever frames wait."""
        while not self.stopping:
            if not self.wakeup.wait(timeout=0.1):
                continue
            self.wakeup.clear()
            try:
                self.work()
            except Exception as exc:  # the thread must survive what the node would
                self.get_logger().error(f'stepping failed ({exc!r})',
                                        throttle_duration_sec=5.0)

    def destroy_node(self):
        """Stop the stepping thread, then destroy the node."""
        self.stopping = True
        self.wakeup.set()
        if self.stepper.is_alive() and threading.current_thread() is not self.stepper:
            self.stepper.join(timeout=30.0)
        return super().destroy_node()

    def on_skeleton(self, msg):
        """Handle one Skeleton3D message now: admit it and step what is pending."""
        with self.lock:
            self.admit(msg)
            self.work()

    def work(self):
        """
        Admit the queued messages, then give every body with frames waiting one step.

        A body's frames that arrived while the previous step ran are folded into this step
        (up to ``max_fold``, :meth:`Recognizer.step_frames`); if frames are still waiting
        afterwards, another round follows (the lock is released in between, so the timer
        and parameter changes run between rounds).
        """
        with self.lock:
            while self.inbox:
                self.admit(deserialize_message(self.inbox.popleft(), Skeleton3D))
            round_start = time.perf_counter()
            stepped = []
            for body_id in list(self.pending):
                if self.pending.get(body_id):
                    stepped.append(body_id)
                    self.step_body(body_id)
            round_s = time.perf_counter() - round_start
            for body_id in stepped:
                self.govern(body_id, round_s)
            more = bool(self.inbox) or any(self.pending.values())
        if more:
            self.wakeup.set()

    def admit(self, msg):
        """Validate one message, reduce it to y_k and queue it for its body's next step."""
        body_id, stamp, frame_id, names, positions, conf = conversions.skeleton_fields(msg)
        if self.body_filter and body_id != self.body_filter:
            return
        frame, why = self.gate.accept(body_id, stamp, frame_id, names, positions, conf)
        sample = None
        if frame is not None:
            restarted = frame.restarted and body_id in self.bodies
            if restarted:
                self.ingest.forget(body_id)
            sample = self.ingest.process(frame)
        elif (why != 'missing_joint' or body_id not in self.bodies
              or not self.gate.advance(body_id, stamp)):
            return  # malformed, stale, far from the clock or a burst: nothing to step on
        else:
            restarted = False
        try:
            self.recognizer_for(body_id)
        except Exception as exc:  # a body that cannot be set up must not take the node down
            self.gate.counts['step_error'] += 1
            self.gate.forget(body_id)
            self.ingest.forget(body_id)
            self.get_logger().error(f'body {printable_id(body_id)}: no filter ({exc!r})',
                                    throttle_duration_sec=5.0)
            return
        st = self.stats[body_id]
        st['seen'] = time.monotonic()
        st['received'] += 1
        queue = self.pending.setdefault(body_id, deque())
        queue.append((stamp, sample, frame_id, msg.header.stamp, restarted))
        limit = max(self.queue_depth, BACKLOG_FOLDS * int(self.max_fold))
        while len(queue) > limit:   # the governor could not keep up: announced (ERROR)
            queue.popleft()
            st['dropped'] += 1
            st['period_dropped'] += 1

    def step_body(self, body_id):
        """Take the body's waiting frames (up to max_fold, up to a restart) and step them."""
        queue = self.pending[body_id]
        rec, st = self.bodies[body_id], self.stats[body_id]
        gov = self.governors.get(body_id)
        # at the fewest particles a step folds every frame that waits: the last lever
        fold = (len(queue) if gov is not None and gov.degraded
                and gov.particles <= gov.minimum else int(self.max_fold))
        batch = [queue.popleft()]
        while queue and len(batch) < fold and not queue[0][4]:
            batch.append(queue.popleft())
        if batch[0][4]:
            rec.reset()
            st['restarts'] += 1
            st['restart'] = True
            self.get_logger().info(f'body {printable_id(body_id)}: its clock jumped; '
                                   'the filter restarts', throttle_duration_sec=5.0)
        for _, sample, frame_id, _, _ in batch:
            if sample is not None:
                st['sample'], st['frame_id'] = sample, frame_id
        t_before = rec.t_prev
        # the hand path is for the RViz markers, which are built only while someone listens
        rec.hand_paths = bool(self.marker_pub.get_subscription_count())
        try:
            result = rec.step_frames([f[0] for f in batch],
                                     [None if f[1] is None else f[1].hand for f in batch])
        except ValueError as exc:
            self.gate.counts['step_refused'] += len(batch)
            self.get_logger().warning(f'body {printable_id(body_id)}: {exc}',
                                      throttle_duration_sec=5.0)
            return
        except Exception as exc:  # a filter fault must not take the node (and all bodies) down
            self.gate.counts['step_error'] += 1
            st['errors'] += 1
            st['period_errors'] += 1
            self.get_logger().error(f'body {printable_id(body_id)}: filter step failed '
                                    f'({exc!r}); the body is re-initialised',
                                    throttle_duration_sec=5.0)
            rec.reset()
            return
        if st['restart'] and (result.initialised or not result.prediction_only):
            # the stream or settings restarted: flagged on the step that drew the particles
            # anew, also when the frames folded after that one were all gated out
            result = replace(result, reinitialised=True)
            st['restart'] = False
        st['interval'] = ((batch[-1][0] - t_before) / len(batch)
                          if t_before is not None and batch[-1][0] > t_before else None)
        self.publish(body_id, batch[-1][3], rec, result)

    def govern(self, body_id, round_s):
        """Let the body's governor set its particles after a step (reduce or restore)."""
        rec, st = self.bodies.get(body_id), self.stats.get(body_id)
        gov = self.governors.get(body_id)
        if rec is None or gov is None or st.get('interval') is None:
            return
        before = gov.particles
        after = gov.update(len(self.pending.get(body_id, ())), round_s, st['interval'])
        if after != before:
            rec.resize(after)
            self.get_logger().warning(
                f'body {printable_id(body_id)}: {"fewer" if after < before else "more"} '
                f'particles, {before} -> {after} (steps folding up to {self.max_fold} '
                'frames ' + ('could not keep up)' if after < before else 'have room again)'),
                throttle_duration_sec=1.0)

    def publish(self, body_id, stamp, rec, result):
        """Publish the posterior, the state estimate and the RViz markers of one step."""
        st = self.stats[body_id]
        header = Header(stamp=stamp,  # the input's stamp, passed through exactly
                        frame_id=f'{body_id}/{self.side}_shoulder')
        self.post_pub.publish(conversions.mode_posterior(
            header, body_id, list(rec.mode_names), result, rec.n_particles))
        nq = rec.arm.nq
        x = np.asarray(result.state_estimate)
        pubs = self.topics.publishers(body_id)
        if pubs is not None and x.size == 2 * nq:
            if self.joint_naming == 'ros4hri' and nq == 4:
                names = human_description_joint_names(self.side, self.topics.name(body_id))
                js = conversions.joint_state(header, names,
                                             to_human_description(x[:nq], self.side))
            else:
                names = arm_joint_names(self.side) if nq == 4 else ('shoulder', 'elbow')
                js = conversions.joint_state(header, names, x[:nq], x[nq:])
            pubs['state'].publish(js)
        interval = (result.t - st['last_t'] if st['last_t'] is not None
                    else 1.0 / float(self.config.nominal_rate_hz))
        st['last_t'] = result.t
        sample = st['sample']
        # RViz markers cost ~0.2 ms a step to build and send: only while someone listens
        if sample is not None and self.marker_pub.get_subscription_count():
            lifetime = MARKER_LIFETIME_FRAMES * max(interval, 1.0 / 1000.0)
            self.marker_pub.publish(conversions.posterior_markers(
                Header(stamp=stamp, frame_id=st['frame_id']),
                f'ocr/{self.topics.name(body_id)}', rec.library.primitives, result,
                to_frame=sample.to_tracker, lifetime_s=lifetime))
        if not result.initialised and result.step_time_ms > 1e3 * interval:
            st['overruns'] += 1
            st['period_overruns'] += 1
        st['steps'] += 1
        st['period_steps'] += 1
        st['frames'] += result.frames
        st['period_frames_stepped'] += result.frames
        st['observations'] += result.observations
        st['folded'] += result.frames if result.frames > 1 else 0
        st['max_frames_per_step'] = max(st['max_frames_per_step'], result.frames)
        st['prediction_only'] += int(result.prediction_only)
        st['reinitialised'] += int(result.reinitialised)
        st['step_ms'].append(result.step_time_ms)
        st['ess'] = result.ess
        st['fallback'] = result.exact_fallback_share

    def forget(self, body_id):
        """Drop a body: its filter, clock, ingest memory, publishers and RViz markers."""
        st = self.stats.pop(body_id, None)
        self.bodies.pop(body_id, None)
        self.pending.pop(body_id, None)
        self.governors.pop(body_id, None)
        self.gate.forget(body_id)
        self.ingest.forget(body_id)
        if st is not None and st['sample'] is not None:
            self.marker_pub.publish(conversions.delete_markers(
                Header(stamp=self.get_clock().now().to_msg(), frame_id=st['frame_id']),
                f'ocr/{self.topics.name(body_id)}'))
        self.topics.remove(body_id)

    def housekeeping(self):
        """
        Drop bodies that left; publish per-body step statistics on /diagnostics.

        ``body_timeout`` counts the time this node ran: a run of this timer more than a
        period late means the process (or the machine) stalled, and frames that arrived
        meanwhile may still wait in the queue, so the stall is not held against the bodies
        (a stall longer than the timeout must not drop and re-initialise every body).
        """
        with self.lock:
            self._housekeeping()

    def _housekeeping(self):
        now = time.monotonic()
        stalled = now - self.last_housekeeping - self.period
        self.last_housekeeping = now
        if stalled > self.period:
            for st in self.stats.values():
                st['seen'] += stalled
        for body_id in list(self.bodies):
            if now - self.stats[body_id]['seen'] > self.body_timeout:
                self.forget(body_id)
                self.get_logger().info(f'body {printable_id(body_id)} left')
        for body_id in self.gate.bodies:      # held by the gate, never stepped
            if body_id not in self.bodies:
                self.gate.forget(body_id)
        frames, total = self.gate.take_period()
        statuses = []
        for body_id, st in self.stats.items():
            ms = np.asarray(st['step_ms']) if st['step_ms'] else np.zeros(1)
            counts = frames.get(body_id, {})
            level, text = frames_verdict(counts, self.period)
            gov = self.governors.get(body_id)
            particles = self.bodies[body_id].n_particles
            per_step = (st['period_frames_stepped'] / st['period_steps']
                        if st['period_steps'] else 0.0)
            if st['period_steps'] and per_step > 1.0:
                text = (f'{per_step:.1f} frames per step (folded: every observation in the '
                        'likelihood); ' + text)
            if gov is not None and gov.degraded:
                level = worst(level, 'WARN')
                text = (f'degraded: {particles} of {gov.full} particles, steps fold up to '
                        f'{self.max_fold} frames and still could not keep up; ' + text)
            if st['period_errors'] or st['period_dropped']:
                level = 'ERROR'
                text = (f"{st['period_errors']} of {st['period_steps']} steps failed, "
                        f"{st['period_dropped']} frames dropped (queue full); " + text)
            values = {'body_id': printable_id(body_id, 80), 'steps': st['steps'],
                      'prediction_only': st['prediction_only'],
                      'reinitialised': st['reinitialised'], 'restarts': st['restarts'],
                      'step_ms_median': f'{np.median(ms):.2f}',
                      'step_ms_p99': f'{np.percentile(ms, 99):.2f}',
                      'ess': f"{st['ess']:.1f}", 'exact_fallback_share': st['fallback'],
                      'particles': particles, 'particles_configured': self.particles,
                      'particle_reductions': gov.reductions if gov else 0,
                      'particle_restorations': gov.restorations if gov else 0,
                      'observations_per_step': f'{per_step:.2f}',
                      'max_frames_per_step': st['max_frames_per_step'],
                      'frames_received': st['received'], 'frames_stepped': st['frames'],
                      'frames_pending': len(self.pending.get(body_id, ())),
                      'frames_folded': st['folded'], 'observations': st['observations'],
                      'frames_dropped': st['dropped'], 'overruns': st['overruns'],
                      'period_overruns': st['period_overruns'], 'errors': st['errors'],
                      'period_errors': st['period_errors'],
                      'period_frames': counts.get('frames', 0),
                      'period_rejected': counts.get('rejected', 0)}
            statuses.append(conversions.diagnostic_status(
                self, f'recognizer: body {self.topics.name(body_id)}', values, level,
                f"{st['steps']} steps; " + text))
            st['period_overruns'] = st['period_steps'] = st['period_errors'] = 0
            st['period_frames_stepped'] = st['period_dropped'] = 0
        counts = dict(self.gate.counts)
        counts.update(bodies=len(self.bodies), period_frames=total['frames'],
                      period_rejected=total['rejected'],
                      period_too_many_bodies=total['too_many_bodies'])
        level, text = frames_verdict(total, self.period)
        if total['too_many_bodies']:
            level = worst(level, 'WARN')
            text += (f"; {total['too_many_bodies']} frames of new bodies refused "
                     f'(max_bodies {self.gate.config.max_bodies} tracked)')
        statuses.append(conversions.diagnostic_status(
            self, 'recognizer: frames', counts, level, f'{len(self.bodies)} bodies; ' + text))
        self.diag_pub.publish(conversions.diagnostics(self, statuses))


def main(args=None):
    """Entry point of ``ros2 run ocr_nodes recognizer``."""
    limit_process()   # one core per recognizer: no BLAS threads on the second
    spin(RecognizerNode, args=args)


if __name__ == '__main__':
    main()
