"""
Issue 18 against the recognizer node: frames that wait are folded in, overload is stated.

The node is built in this process; frames are admitted to its per-body queues (``admit``,
what its stepping thread does with each frame the subscription took off DDS) and it steps
through ``work`` (one round of its stepping thread), so the test decides how many frames
arrive between two steps; what it publishes is received by a listener node over DDS on
loopback. A short soak runs the nodes as processes (one recognizer per body) on a live
120 Hz stream.
"""
import time

import numpy as np
import pytest

pytestmark = pytest.mark.ros


def _skeleton(t, hand, body='0'):
    from geometry_msgs.msg import Point
    from ocr_msgs.msg import Skeleton3D
    from ocr_nodes.ros.conversions import seconds_to_stamp
    pts = {'r_shoulder': (0.0, -0.2, 1.4), 'r_elbow': (0.05, -0.25, 1.12), 'r_hand': hand,
           'l_shoulder': (0.0, 0.2, 1.4)}
    msg = Skeleton3D(body_id=body, joint_names=list(pts))
    msg.header.frame_id = 'mocap'
    msg.header.stamp = seconds_to_stamp(t)
    msg.positions = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in pts.values()]
    return msg


def _frames(n, rate_hz, t0=100.0):
    """Return frames of a hand moving slowly forward and up, sampled at ``rate_hz``."""
    t = t0 + np.arange(n) / rate_hz
    s = np.clip((t - t0) / (n / rate_hz), 0.0, 1.0)
    hand = np.c_[0.25 + 0.2 * s, -0.25 + 0.0 * s, 1.05 + 0.15 * s]
    return [_skeleton(ti, hi) for ti, hi in zip(t, hand)]


class Listener:
    def __init__(self):
        from diagnostic_msgs.msg import DiagnosticArray
        from ocr_msgs.msg import ModePosterior
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.node = rclpy.create_node('realtime_listener')
        self.posts, self.diags = [], []
        self.node.create_subscription(ModePosterior, 'mode_posterior', self.posts.append, 1000)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 100)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)

    def spin(self, seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end and not (until and until()):
            self.executor.spin_once(timeout_sec=0.02)

    def body_status(self):
        for arr in reversed(self.diags):
            for st in arr.status:
                if st.name.startswith('recognizer: body'):
                    return st, {v.key: v.value for v in st.values}
        return None, {}

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()


def _node(**params):
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    from rclpy.parameter import Parameter
    params.setdefault('diagnostics_period', 60.0)
    return RecognizerNode(parameter_overrides=[Parameter(k, value=v)
                                               for k, v in params.items()])


def test_frames_that_wait_are_folded_into_the_next_step(rclpy_context):
    node = _node(particles=60, max_fold=4)
    listener = Listener()
    try:
        frames = _frames(41, 120.0)
        node.on_skeleton(frames[0])                  # initialises the filter
        for k in range(1, 41, 4):                    # 4 frames arrive during each step
            for m in frames[k:k + 4]:
                node.admit(m)
            node.work()
        listener.spin(3.0, until=lambda: len(listener.posts) >= 11)
        st = node.stats['0']
        assert st['steps'] == 11 and st['frames'] == st['received'] == 41
        assert st['observations'] == 41 and st['folded'] == 40 and st['dropped'] == 0
        posts = listener.posts
        assert len(posts) == 11
        stamps = [p.header.stamp.sec + 1e-9 * p.header.stamp.nanosec for p in posts]
        np.testing.assert_allclose(stamps, 100.0 + np.r_[0, 4:41:4] / 120.0, atol=1e-6)
        assert all(abs(sum(p.probabilities) - 1.0) < 1e-9 for p in posts)
        node.housekeeping()
        listener.spin(3.0, until=lambda: listener.body_status()[0] is not None)
        status, values = listener.body_status()
        assert values['frames_received'] == values['frames_stepped'] == '41'
        assert values['frames_dropped'] == '0' and values['particles'] == '60'
        assert float(values['observations_per_step']) == pytest.approx(41 / 11, abs=0.005)
        assert 'frames per step' in status.message
    finally:
        listener.close()
        node.destroy_node()


def test_overload_cuts_particles_says_so_and_loses_no_frame(rclpy_context):
    from diagnostic_msgs.msg import DiagnosticStatus
    node = _node(particles=400, min_particles=50, max_fold=4)
    listener = Listener()
    try:
        frames = _frames(1 + 10 * 6 + 30 * 2, 120.0)
        node.on_skeleton(frames[0])
        k = 1
        for arrive in [6] * 10:                      # more frames per step than max_fold
            for m in frames[k:k + arrive]:
                node.admit(m)
            k += arrive
            node.work()
        gov = node.governors['0']
        assert gov.degraded and node.bodies['0'].n_particles < 400
        assert node.bodies['0'].n_particles >= 50 and node.stats['0']['dropped'] == 0
        node.housekeeping()
        listener.spin(3.0, until=lambda: listener.body_status()[0] is not None)
        status, values = listener.body_status()
        assert status.level == DiagnosticStatus.WARN, status.message
        assert 'degraded' in status.message and 'particles' in status.message
        assert int(values['particles']) < int(values['particles_configured']) == 400
        assert int(values['particle_reductions']) >= 1 and values['frames_dropped'] == '0'
        for arrive in [2] * 30:                      # the stream slows down: the backlog drains
            for m in frames[k:k + arrive]:
                node.admit(m)
            k += arrive
            node.work()
        while any(node.pending.values()):
            node.work()
        st = node.stats['0']
        assert k == len(frames) and st['received'] == st['frames'] == len(frames)
        assert st['observations'] == len(frames) and st['dropped'] == 0
        listener.spin(3.0, until=lambda: len(listener.posts) >= st['steps'])
        posts_p = [p.particles for p in listener.posts]
        assert min(posts_p) < 400 and posts_p[0] == 400   # ModePosterior.particles says so
    finally:
        listener.close()
        node.destroy_node()


def test_soak_of_two_bodies_at_120_hz_uses_every_frame():
    # the benchmark itself, briefly: two recognizer processes on a live 120 Hz stream; every
    # frame is stepped (most folded), none dropped, and the stream is kept up with
    from argparse import Namespace

    from ocr_nodes.bench.soak import run_benchmark
    out = run_benchmark(Namespace(duration=8.0, quick=True, particles=[100], sample_s=4.0,
                                  rate=120.0, seed=0, bodies=2, per_body=True, json=True))
    assert all(out['nodes_alive_at_end'].values())
    assert out['frames_dropped'] == 0
    gate = out['gate_counts']
    assert sum(int(g['frames']) for g in gate.values()) == out['published'], gate
    assert out['frames_stepped'] == out['published'], out['recognizer_counts']
    assert out['posteriors'] <= out['published']
