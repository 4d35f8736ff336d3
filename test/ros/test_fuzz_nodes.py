"""
Bad input, faults and recovery against the running nodes (real processes, loopback DDS).

A clean stream from the bundled 7 fps bag is sent once to fresh ``skeleton_ingest`` and
``recognizer`` processes, and once more to fresh processes with every kind of tracker junk
interleaved. The nodes must stay up, count the junk by reason on /diagnostics, and give the
clean frames exactly the posteriors of the clean run (junk never moves the filter).
"""
import math
import pathlib
import signal
import subprocess
import time

from conftest import console_script
import numpy as np
from ocr_nodes.core.files import bags
import pytest

pytestmark = pytest.mark.ros
BAG = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_7hz'
N_CLEAN = 24
RECOGNIZER_ARGS = ['-p', 'particles:=40', '-p', 'seed:=5', '-p', 'input_reliable:=true',
                   '-p', 'input_queue_depth:=2000', '-p', 'diagnostics_period:=0.25',
                   '-p', 'body_timeout:=1.0']


def _start(name, args, env):
    return subprocess.Popen([console_script(name), '--ros-args', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def _clean_messages():
    from ocr_msgs.msg import Skeleton3D
    from rclpy.serialization import deserialize_message
    msgs = []
    for topic, _, _, raw in bags.iter_messages(BAG, ['/skeleton']):
        msgs.append(deserialize_message(raw, Skeleton3D))
        if len(msgs) == N_CLEAN:
            break
    return msgs


def _copy(msg):
    from ocr_msgs.msg import Skeleton3D
    from rclpy.serialization import deserialize_message, serialize_message
    return deserialize_message(serialize_message(msg), Skeleton3D)


def _junk(prev, nxt):
    """Junk to send after clean frame ``prev`` (``nxt`` is the next clean frame)."""
    out = []
    j = prev.joint_names.index('r_hand')
    for value in (math.nan, math.inf, -math.inf, 1e12):      # bad coordinates
        m = _copy(prev)
        m.positions[j].x = value
        out.append(m)
    m = _copy(prev)
    m.joint_names = m.joint_names[:3]                          # lengths differ
    out.append(m)
    m = _copy(prev)
    m.joint_names, m.positions, m.confidences = [], [], []      # empty
    out.append(m)
    m = _copy(prev)
    m.joint_names = ['x_' + n for n in m.joint_names]          # unknown joints only
    out.append(m)
    m = _copy(prev)
    m.confidences = [1.0] * len(m.joint_names)
    m.confidences[j] = -0.5                                     # negative confidence
    out.append(m)
    m = _copy(m)
    m.confidences[j] = 1.7                                      # confidence > 1
    out.append(m)
    m = _copy(prev)
    m.header.stamp.sec -= 3                                     # time going backwards
    out.append(m)
    out.append(_copy(prev))                                     # duplicate
    t0 = prev.header.stamp.sec + 1e-9 * prev.header.stamp.nanosec
    for k in range(1, 6):                                       # burst at 500 Hz
        m = _copy(prev)
        t = t0 + 0.002 * k
        m.header.stamp.sec, m.header.stamp.nanosec = int(t), int(round((t % 1) * 1e9))
        out.append(m)
    m = _copy(nxt)
    m.body_id = 'ghost'                                         # an unknown body
    out.append(m)
    return out


class Session:
    """One pair of fresh ingest + recognizer processes and a test node."""

    def __init__(self, env, name):
        from diagnostic_msgs.msg import DiagnosticArray
        from ocr_msgs.msg import ModePosterior, Skeleton3D
        import rclpy
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        self.ingest = _start('skeleton_ingest', ['-p', 'diagnostics_period:=0.25', '-p',
                                                 'input_reliable:=true', '-p',
                                                 'input_queue_depth:=2000'], env)
        self.recognizer = _start('recognizer', RECOGNIZER_ARGS, env)
        self.node = rclpy.create_node(name)
        self.posts, self.diags = [], []
        self.node.create_subscription(ModePosterior, 'mode_posterior', self.posts.append, 5000)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 500)
        qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
        self.pub = self.node.create_publisher(Skeleton3D, 'skeleton', qos)
        self.spin_until(lambda: self.pub.get_subscription_count() >= 2
                        and self.node.count_publishers('mode_posterior') >= 1, 60)
        self.spin(1.0)

    def spin(self, seconds):
        import rclpy
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)

    def spin_until(self, predicate, timeout):
        import rclpy
        end = time.monotonic() + timeout
        while not predicate() and time.monotonic() < end:
            rclpy.spin_once(self.node, timeout_sec=0.02)
        assert predicate(), 'timed out'

    def send(self, msgs, pause=0.0):
        for m in msgs:
            self.pub.publish(m)
            if pause:
                self.spin(pause)

    def counts(self, prefix):
        for d in reversed(self.diags):
            for st in d.status:
                if st.name.startswith(prefix):
                    return {v.key: v.value for v in st.values}
        return {}

    def close(self):
        self.node.destroy_node()
        return _stop(self.ingest), _stop(self.recognizer)


def _by_stamp(posts, body='0'):
    out = {}
    for p in posts:
        if p.body_id == body and not p.prediction_only:
            out[(p.header.stamp.sec, p.header.stamp.nanosec)] = np.array(p.probabilities)
    return out


def test_junk_is_rejected_counted_and_never_moves_the_filter(ros_env, rclpy_context):
    clean = _clean_messages()
    a = Session(ros_env, 'fuzz_clean')
    try:
        a.send(clean)
        a.spin_until(lambda: len(a.posts) >= N_CLEAN, 90)
    finally:
        codes_a = a.close()
    ref = _by_stamp(a.posts)     # frames the filter updated on (outliers in the bag are not)
    assert len(ref) >= N_CLEAN - 3
    b = Session(ros_env, 'fuzz_dirty')
    try:
        for k, m in enumerate(clean):
            b.send([m])
            if 0 < k < N_CLEAN - 1:
                b.send(_junk(m, clean[k + 1]))
        b.spin_until(lambda: len(_by_stamp(b.posts)) >= len(ref), 90)
        b.spin(0.6)
        assert b.ingest.poll() is None and b.recognizer.poll() is None, 'a node died on junk'
        rec, ing = b.counts('recognizer: frames'), b.counts('skeleton_ingest')
    finally:
        codes_b = b.close()
    assert codes_a == (0, 0) and codes_b == (0, 0), (codes_a, codes_b)
    got = _by_stamp(b.posts)
    assert set(ref) == set(got)
    for key in ref:
        np.testing.assert_allclose(got[key], ref[key], atol=1e-12, err_msg=str(key))
    n = N_CLEAN - 2
    for counts in (rec, ing):
        assert int(counts['malformed']) == n, (rec, ing)
        assert int(counts['empty']) == n, counts
        assert int(counts['missing_joint']) >= 7 * n, counts      # bad coords, confidences
        assert int(counts['stale_stamp']) >= 2 * n, counts        # backwards, duplicate
        assert int(counts['nonfinite_joint']) >= 3 * n, counts
        assert int(counts['implausible_joint']) >= n, counts
        assert int(counts['bad_confidence']) >= 2 * n, counts
    assert int(rec['burst']) == 5 * n, rec
    assert 'burst' not in ing          # the ingest node keeps every frame by default


def test_gap_of_seconds_and_killed_node_recover(ros_env, rclpy_context):
    from ocr_msgs.msg import ModeLabel
    from ocr_nodes.core.recognition.primitives import default_library_path, load_library
    from rclpy.serialization import deserialize_message
    names = list(load_library(default_library_path()).mode_names)
    truth = [deserialize_message(raw, ModeLabel).mode
             for _, _, _, raw in bags.iter_messages(BAG, ['/skeleton/ground_truth'])]
    from ocr_msgs.msg import Skeleton3D
    msgs = [deserialize_message(raw, Skeleton3D)
            for _, _, _, raw in bags.iter_messages(BAG, ['/skeleton'])]
    s = Session(ros_env, 'fuzz_faults')
    try:
        s.send(msgs[:20])
        s.spin_until(lambda: len(s.posts) >= 20, 90)
        s.send(msgs[41:70])                                   # a 3 s gap in the stream
        s.spin_until(lambda: len(s.posts) >= 49, 90)
        after_gap = [p for p in s.posts[20:] if p.body_id == '0']
        acc = np.mean([p.map_mode == truth[41 + k] for k, p in enumerate(after_gap)][10:])
        assert acc >= 0.8, acc
        s.recognizer.send_signal(signal.SIGKILL)              # killed mid-stream
        s.recognizer.wait(timeout=10)
        s.send(msgs[70:80], pause=0.05)
        assert s.ingest.poll() is None, 'ingest died with the recognizer'
        s.recognizer = _start('recognizer', RECOGNIZER_ARGS, ros_env)
        # the dead reader may still count as matched until its lease expires: feed frames
        # one at a time until the new process answers, then the rest of the segment
        n0 = len(s.posts)
        k = 80
        deadline = time.monotonic() + 90
        while len(s.posts) == n0 and time.monotonic() < deadline:
            s.send([msgs[k]], pause=0.2)
            k += 1
        assert len(s.posts) > n0, 'restarted recognizer never answered'
        s.send(msgs[k:k + 40])
        s.spin_until(lambda: len(s.posts) >= n0 + 40, 90)
        index = {(m.header.stamp.sec, m.header.stamp.nanosec): i for i, m in enumerate(msgs)}
        resumed = s.posts[n0:]
        hits = [p.map_mode == truth[index[(p.header.stamp.sec, p.header.stamp.nanosec)]]
                for p in resumed]
        acc = np.mean(hits[10:])
        assert acc >= 0.8, acc
        assert list(resumed[0].modes) == names
    finally:
        codes = s.close()
    assert codes == (0, 0), codes


def test_a_stalled_process_keeps_its_bodies(rclpy_context):
    # body_timeout counts the time the node ran: after a stall (SIGSTOP, swap, a busy
    # machine) the frames that arrived meanwhile wait in the queue, and dropping the body
    # then re-initialised its filter (an earlier demo run lost 4 points of accuracy so)
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    from rclpy.parameter import Parameter
    node = RecognizerNode(parameter_overrides=[
        Parameter('particles', value=40), Parameter('body_timeout', value=1.0),
        Parameter('diagnostics_period', value=0.25)])
    try:
        for msg in _clean_messages()[:3]:
            node.on_skeleton(msg)
        assert list(node.bodies) == ['0'] and node.stats['0']['steps'] == 3
        # the process stood still for 3 s (no timer, no callbacks): kept
        node.last_housekeeping -= 3.0
        node.stats['0']['seen'] -= 3.0
        node.housekeeping()
        assert list(node.bodies) == ['0'] and node.stats['0']['steps'] == 3
        # the node ran, the body sent nothing for 3 s: it left
        node.stats['0']['seen'] -= 3.0
        node.housekeeping()
        assert node.bodies == {} and node.stats == {}
    finally:
        node.destroy_node()


def test_soak_runs_one_recognizer_process_per_body():
    # the multi-body benchmark itself (ocr bench soak --per-body --bodies 3), briefly: every
    # body gets its own namespaced recognizer, each publishes posteriors for its body only
    from argparse import Namespace

    from ocr_nodes.bench.soak import run_benchmark
    out = run_benchmark(Namespace(duration=6.0, quick=True, particles=[30], sample_s=2.0,
                                  rate=30.0, seed=0, bodies=3, per_body=True, json=True))
    assert out['bodies'] == 3 and out['recognizer_processes'] == 3
    assert all(out['nodes_alive_at_end'].values())
    counts = out['posteriors_per_body']
    assert set(counts) == {'0', '1', '2'} and all(c > 30 for c in counts.values())
    assert sum(counts.values()) == out['posteriors'] <= out['published']
