"""
Bad input, faults and recovery against the running nodes (real processes, loopback DDS).

A clean stream from the bundled 7 fps bag is sent once to fresh ``skeleton_ingest`` and
``recognizer`` processes, and once more to fresh processes with every kind of tracker junk
interleaved. The nodes must stay up, count the junk by reason on /diagnostics, and give the
clean frames exactly the posteriors of the clean run (junk never moves the filter). A 50 s
fuzz run then sends random bodies (ids of 0-10,000 characters of any kind, random stamps,
joint sets, sizes, bursts of new bodies) beside one good body and single bad frames of the
good body's own: no crash, RSS growth under 10 %, every frame counted, and the good body's
posteriors back within 1 s of each bad frame.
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
                   '-p', 'body_timeout:=1.0',
                   # frame by frame (a posterior per frame, comparable across runs): no
                   # folded steps, no particle cuts under load
                   '-p', 'max_fold:=1', '-p', 'min_particles:=40',
                   '-p', 'min_interval:=0.01']    # the 500 Hz bursts of _junk: 5 frames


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
        # 60 frames: where the new filter starts depends on when it answered (40 particles),
        # so its accuracy over 30 frames ranged 0.73-1.0 in 14 runs under load; over 50 it
        # varies less
        s.send(msgs[k:k + 60])
        s.spin_until(lambda: len(s.posts) >= n0 + 60, 90)
        index = {(m.header.stamp.sec, m.header.stamp.nanosec): i for i, m in enumerate(msgs)}
        resumed = s.posts[n0:]
        hits = [p.map_mode == truth[index[(p.header.stamp.sec, p.header.stamp.nanosec)]]
                for p in resumed]
        acc = np.mean(hits[10:])
        assert acc >= 0.8, acc
        assert list(resumed[0].modes) == names + ['rest']     # the library's, then rest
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


FUZZ_SECONDS = 50.0      # the whole test, start-up and drain included, takes about 60 s
GOOD_RATE_HZ = 15.0


def _rss_kib(pid):
    for line in pathlib.Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1])
    raise AssertionError(f'process {pid} has no VmRSS: it died')


def _any_text(rng, length):
    """Return random text of any characters (NULs too; no surrogates: not in UTF-8)."""
    pools = ((0x00, 0x7f), (0x80, 0x7ff), (0x800, 0xd7ff), (0xe000, 0xffff),
             (0x10000, 0x10ffff))
    return ''.join(chr(rng.randint(*pools[rng.randrange(5)])) for _ in range(length))


def _id_length(rng):
    return rng.choice((0, 1, 2, 5, 8, 16, 33, 64, 219, 220, 300, 1000, 4000, 10_000))


def _ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def _stamp_of(msg, t):
    from ocr_nodes.ros.conversions import seconds_to_stamp
    msg.header.stamp = seconds_to_stamp(t)
    return msg


class Fuzzer:
    """Make random frames of random bodies, and single bad frames of the good body."""

    def __init__(self, rng, clean):
        from ocr_nodes.core.tracking.skeleton import KNOWN_JOINTS
        self.rng, self.clean = rng, clean
        self.known = sorted(KNOWN_JOINTS)

    def good(self, k, t):
        m = _copy(self.clean[k % len(self.clean)])
        m.body_id = 'good'
        return _stamp_of(m, t)

    def bad_for_good(self, last, t):
        """One bad frame of the good body (``last``: its latest good frame at ``t``)."""
        import math
        rng, m = self.rng, _copy(last)
        kind = rng.choice(('2038', '1970', 'far_back', 'ahead_2s', 'ahead_half_s',
                           'duplicate', 'nan', 'inf', 'huge', 'old_missing_joint',
                           'missing_joint', 'mismatched', 'empty', 'confidence', 'many_joints',
                           'unknown_joints'))
        j = m.joint_names.index('r_hand')
        if kind == '2038':
            _stamp_of(m, 2.15e9)
        elif kind == '1970':
            _stamp_of(m, 3.0)
        elif kind == 'far_back':
            _stamp_of(m, t - 30.0)
        elif kind == 'ahead_2s':
            _stamp_of(m, t + 2.0)
        elif kind == 'ahead_half_s':
            _stamp_of(m, t + 0.5)
        elif kind in ('nan', 'inf', 'huge'):
            m.positions[j].y = {'nan': math.nan, 'inf': -math.inf, 'huge': 1e12}[kind]
        elif kind == 'old_missing_joint':
            del m.joint_names[j], m.positions[j]
            _stamp_of(m, t - 1.0)
        elif kind == 'missing_joint':
            del m.joint_names[j], m.positions[j]
            _stamp_of(m, t + 0.01)
        elif kind == 'mismatched':
            m.joint_names = m.joint_names[:-1]
        elif kind == 'empty':
            m.joint_names, m.positions, m.confidences = [], [], []
        elif kind == 'confidence':
            m.confidences = [rng.choice((-0.5, 1.7, float('nan')))] * len(m.joint_names)
        elif kind == 'many_joints':
            self._joints(m, rng.randint(1000, 5000))
        else:
            m.joint_names = ['x_' + n for n in m.joint_names]
        return kind, m

    def _joints(self, m, n):
        from geometry_msgs.msg import Point
        rng = self.rng
        names = [rng.choice(self.known) if rng.random() < 0.7
                 else _any_text(rng, rng.randint(0, 12)) for _ in range(n)]
        vals = (0.0, 1.0, -2.5, float('nan'), float('inf'), 1e12, -1e-300)
        m.joint_names = names
        m.positions = [Point(x=rng.uniform(-3, 3), y=rng.choice(vals) if rng.random() < 0.1
                             else rng.uniform(-3, 3), z=rng.uniform(-3, 3)) for _ in names]
        if rng.random() < 0.3:
            m.confidences = [rng.uniform(-0.5, 1.5) for _ in names]

    def junk(self, t):
        """Return a frame of a random body: random id, stamp, joint set and size."""
        from ocr_msgs.msg import Skeleton3D
        rng = self.rng
        if rng.random() < 0.25:               # a well-formed arm under a random id
            m = _copy(self.clean[rng.randrange(len(self.clean))])
        else:
            m = Skeleton3D()
            self._joints(m, rng.choice((0, 1, 3, 5, 10, 30, rng.randint(0, 300))))
            if rng.random() < 0.1:
                m.positions = m.positions[:max(0, len(m.positions) - 1)]
        m.body_id = _any_text(rng, _id_length(rng))
        m.header.frame_id = _any_text(rng, rng.choice((0, 5, 100)))
        stamp = rng.choice((t, t, t + rng.uniform(-5, 5), 0.0, 2.15e9, -1e9, 3.0))
        _stamp_of(m, stamp)
        if rng.random() < 0.05:
            m.header.stamp.nanosec = rng.randint(1_000_000_000, 2 ** 32 - 1)   # out of range
        return m


def test_fuzz_live_nodes_with_random_ids_stamps_joints_sizes_and_bodies(
        ros_env, rclpy_context, tmp_path):
    # 50 s of random input against the live nodes: nothing crashes, memory stays flat,
    # every frame is counted, and the good body's posteriors come back within 1 s of
    # any single bad frame of its own
    import random

    from diagnostic_msgs.msg import DiagnosticArray
    from ocr_msgs.msg import ModePosterior, Skeleton3D
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    rng = random.Random(1616)
    fuzzer = Fuzzer(rng, _clean_messages())
    common = ['-p', 'input_reliable:=true', '-p', 'input_queue_depth:=50000',
              '-p', 'diagnostics_period:=0.5', '-p', 'body_timeout:=1.0']
    logs = {name: open(tmp_path / f'{name}.log', 'w') for name in ('ingest', 'recognizer')}

    def start(exe, args, log):
        return subprocess.Popen([console_script(exe), '--ros-args', *common, *args],
                                env=ros_env, stdout=log, stderr=subprocess.STDOUT)
    ingest = start('skeleton_ingest', ['-p', 'max_bodies:=6'], logs['ingest'])
    recognizer = start('recognizer', ['-p', 'particles:=30', '-p', 'max_bodies:=4'],
                       logs['recognizer'])
    node = rclpy.create_node('fuzz_live')
    good_posts, diags = [], []

    def on_post(p):
        if p.body_id == 'good':
            good_posts.append((time.monotonic(), _ns(p), p.prediction_only, p.reinitialised))
    node.create_subscription(ModePosterior, 'mode_posterior', on_post, 5000)
    node.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 1000)
    pub = node.create_publisher(Skeleton3D, 'skeleton', QoSProfile(
        depth=50000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE))

    def spin(seconds):
        end = time.monotonic() + seconds
        while True:
            rclpy.spin_once(node, timeout_sec=max(0.0, min(0.01, end - time.monotonic())))
            if time.monotonic() >= end:
                return

    def latest(prefix):
        for d in reversed(diags):
            for st in d.status:
                if st.name.startswith(prefix):
                    return {v.key: v.value for v in st.values}
        return {}

    sent, good_sent, bad_sent = 0, [], []
    rss = {}
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
                pub.get_subscription_count() >= 2 and node.count_publishers('mode_posterior')):
            spin(0.05)
        assert pub.get_subscription_count() >= 2, 'nodes did not come up'
        spin(1.0)
        t0, wall0 = time.time(), time.monotonic()
        k, next_bad, last = 0, wall0 + 2.0, None
        while time.monotonic() - wall0 < FUZZ_SECONDS:
            t = t0 + k / GOOD_RATE_HZ
            last = fuzzer.good(k, t)
            pub.publish(last)
            good_sent.append((time.monotonic(), _ns(last)))
            sent += 1
            k += 1
            now = time.monotonic()
            if now >= next_bad and now - wall0 < FUZZ_SECONDS - 2.0:
                kind, bad = fuzzer.bad_for_good(last, t)
                pub.publish(bad)
                bad_sent.append((time.monotonic(), kind))
                sent += 1
                next_bad = now + rng.uniform(0.4, 1.0)
            burst = rng.choice((0, 1, 2, 3, 5, 8)) if rng.random() > 0.02 else 40
            for _ in range(burst):                       # other bodies, most of them junk
                pub.publish(fuzzer.junk(t))
                sent += 1
            if not rss and now - wall0 > 10.0:           # after the warm-up
                rss = {'ingest': _rss_kib(ingest.pid), 'recognizer': _rss_kib(recognizer.pid)}
            spin(max(0.0, wall0 + k / GOOD_RATE_HZ - time.monotonic()))
        for _ in range(int(1.5 * GOOD_RATE_HZ)):         # the last bad frame resolves
            t = t0 + k / GOOD_RATE_HZ
            m = fuzzer.good(k, t)
            pub.publish(m)
            good_sent.append((time.monotonic(), _ns(m)))
            sent += 1
            k += 1
            spin(1.0 / GOOD_RATE_HZ)
        rss_end = {'ingest': _rss_kib(ingest.pid), 'recognizer': _rss_kib(recognizer.pid)}
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not all(
                int(latest(p).get('frames', -1)) == sent
                for p in ('skeleton_ingest: frames', 'recognizer: frames')):
            spin(0.1)
        alive = ingest.poll() is None and recognizer.poll() is None
        counts = {p: latest(p) for p in ('skeleton_ingest: frames', 'recognizer: frames')}
    finally:
        node.destroy_node()
        codes = _stop(ingest), _stop(recognizer)
        for log in logs.values():
            log.close()
    tail = {n: (tmp_path / f'{n}.log').read_text()[-3000:] for n in logs}
    assert alive and codes == (0, 0), (codes, tail)
    for name in rss:
        growth = rss_end[name] / rss[name] - 1.0
        assert growth < 0.10, (name, rss[name], rss_end[name])
    for prefix, c in counts.items():                    # every frame accounted for
        assert int(c['frames']) == sent, (prefix, c, sent)
        assert int(c['accepted']) + int(c['rejected']) == sent, (prefix, c)
        for reason in ('malformed', 'empty', 'missing_joint', 'stale_stamp', 'clock_jump',
                       'too_many_bodies', 'restarts', 'bad_confidence', 'nonfinite_joint'):
            assert int(c.get(reason, 0)) > 0, (prefix, reason, c)
    # after each bad frame of its own, the good body's posteriors flow again within 1 s
    send_of = {ns: w for w, ns in good_sent}
    answered = [(r, send_of.get(ns)) for r, ns, _, _ in good_posts]
    assert len(bad_sent) > 30
    late = []
    for w_bad, kind in bad_sent:
        after = [r for r, w in answered if w is not None and w > w_bad]
        if not after or min(after) - w_bad > 1.0:
            late.append((kind, min(after) - w_bad if after else None))
    assert not late, late
    # a prediction-only posterior is never stamped before the step it follows, unless the
    # body's clock restarted in between (a frame far ahead, then the stream's own frames:
    # that posterior is flagged reinitialised, even when the frames folded into its step
    # were all gated out, as happens under load)
    for (_, s0, _, _), (_, s1, prediction_only, reinitialised) in zip(good_posts,
                                                                      good_posts[1:]):
        assert not prediction_only or reinitialised or s1 > s0, (s0, s1)
