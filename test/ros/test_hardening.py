"""
Issue 16 against the nodes themselves: ids, stamps, bodies that leave, parameters, levels.

The nodes are built in this process and fed through their subscription callbacks (the
frames the tracker would send); what they publish is received by a listener node over DDS
on loopback, and parameters are set through the node's public parameter API, the path the
parameter services take.
"""
import pathlib
import random
import subprocess
import time

from conftest import console_script
import numpy as np
from ocr_nodes.core.files import bags
import pytest

pytestmark = pytest.mark.ros
BAG = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_7hz'


def _random_id(rng, length):
    """Any characters (no surrogates: they cannot be sent as UTF-8)."""
    pools = [(0x20, 0x7e), (0x00, 0x1f), (0xa0, 0x2fff), (0xe000, 0xfffd), (0x10000, 0x10ffff)]
    out = []
    for _ in range(length):
        lo, hi = pools[rng.randrange(len(pools))]
        out.append(chr(rng.randint(lo, hi)))
    return ''.join(out)


def test_topic_names_are_valid_bounded_and_injective(rclpy_context):
    import rclpy
    from ocr_nodes.ros.params import MAX_NAME_LENGTH, topic_safe
    from sensor_msgs.msg import JointState
    rng = random.Random(16)
    ids = ['', '0', '7', 'b7', 'b07', 'alice', 'Alice', 'a/b', 'a_b', 'a b', 'a__b', '_',
           '~x', '{x}', '7' * 31, '7' * 32, 'x' * 32, 'x' * 33, 'x' * 219, 'x' * 220,
           'é', 'e\u0301', '\x00', 'a\x00b']
    ids += [_random_id(rng, n) for n in (1, 2, 5, 40, 300, 10_000) for _ in range(30)]
    names = {}
    node = rclpy.create_node('topic_name_test', namespace='/a_long_namespace/lab1')
    try:
        for body_id in ids:
            name = topic_safe(body_id)
            assert 0 < len(name) <= MAX_NAME_LENGTH == 32, (body_id[:40], name)
            assert names.setdefault(name, body_id) == body_id, (body_id[:40], name)
            pub = node.create_publisher(JointState,
                                        f'humans/bodies/{name}/estimated_joint_states', 1)
            node.destroy_publisher(pub)
    finally:
        node.destroy_node()
    assert topic_safe('alice') == 'alice' and topic_safe('7') == 'b7'
    assert topic_safe('a/b') != topic_safe('a_b') and topic_safe('b7') != topic_safe('7')


def _skeleton(t, body='0', hand=(0.25, -0.25, 1.05), frame='mocap', drop=None):
    from geometry_msgs.msg import Point
    from ocr_msgs.msg import Skeleton3D
    from ocr_nodes.ros.conversions import seconds_to_stamp
    pts = {'r_shoulder': (0.0, -0.2, 1.4), 'r_elbow': (0.05, -0.25, 1.12), 'r_hand': hand,
           'l_shoulder': (0.0, 0.2, 1.4)}
    if drop:
        pts.pop(drop)
    msg = Skeleton3D(body_id=body, joint_names=list(pts))
    msg.header.frame_id = frame
    msg.header.stamp = seconds_to_stamp(t)
    msg.positions = [Point(x=p[0], y=p[1], z=p[2]) for p in pts.values()]
    return msg


class Harness:
    """A node under test, a listener on its outputs, and one executor for both."""

    def __init__(self, node, topics):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        self.node = node
        self.listener = rclpy.create_node('hardening_listener')
        self.got = {name: [] for name in topics}
        for name, (msg_type, topic) in topics.items():
            self.listener.create_subscription(msg_type, topic, self.got[name].append, 1000)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.listener)

    def spin(self, seconds=0.3, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end and not (until and until()):
            self.executor.spin_once(timeout_sec=0.02)

    def statuses(self, prefix):
        """Return the latest /diagnostics statuses whose names start with ``prefix``."""
        for arr in reversed(self.got['diag']):
            found = [s for s in arr.status if s.name.startswith(prefix)]
            if found:
                return found
        return []

    def close(self):
        self.executor.shutdown()
        self.listener.destroy_node()
        self.node.destroy_node()


def _ingest(**params):
    from ocr_nodes.ros.skeleton_ingest_node import SkeletonIngestNode
    from rclpy.parameter import Parameter
    return SkeletonIngestNode(parameter_overrides=[Parameter(k, value=v)
                                                   for k, v in params.items()])


def _body_topics(node):
    return sorted(n for n, _ in node.get_topic_names_and_types()
                  if n.startswith('/humans/bodies/'))


def test_ingest_frees_what_a_body_held_when_it_leaves(rclpy_context):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    node = _ingest(body_timeout=0.2, max_bodies=3, diagnostics_period=60.0)
    h = Harness(node, {'diag': (DiagnosticArray, '/diagnostics')})
    try:
        base = len(list(node.publishers))
        for k in range(5):                                   # 5 bodies, 3 held
            node.on_skeleton(_skeleton(10.0, body=f'body{k}'))
        assert len(list(node.publishers)) == base + 2 * 3
        assert len(_body_topics(node)) == 6
        node.housekeeping()                                  # the bound refused two
        h.spin(1.0, until=lambda: h.statuses('skeleton_ingest: frames'))
        (frames,) = h.statuses('skeleton_ingest: frames')
        values = {v.key: v.value for v in frames.values}
        assert frames.level == DiagnosticStatus.WARN, frames.message
        assert values['period_too_many_bodies'] == '2' and values['too_many_bodies'] == '2'
        assert 'refused' in frames.message
        time.sleep(0.3)
        node.housekeeping()                                  # all three timed out
        assert len(list(node.publishers)) == base
        assert node.gate.bodies == [] and len(node.topics) == 0
        deadline = time.monotonic() + 5
        while _body_topics(node) and time.monotonic() < deadline:
            h.spin(0.1)
        assert _body_topics(node) == []
        node.on_skeleton(_skeleton(11.0, body='body4'))      # room again
        assert node.gate.bodies == ['body4']
    finally:
        h.close()


def test_ingest_warns_per_body_above_five_percent_rejected(rclpy_context):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    node = _ingest(diagnostics_period=60.0)
    h = Harness(node, {'diag': (DiagnosticArray, '/diagnostics')})
    try:
        t = 100.0
        for k in range(40):
            t += 1 / 30
            node.on_skeleton(_skeleton(t, body='good'))
            node.on_skeleton(_skeleton(t, body='noisy'))
            if k % 10 == 0:
                node.on_skeleton(_skeleton(t, body='noisy'))        # duplicate: 4 of 44
                node.on_skeleton(_skeleton(t + 0.001, body='good', drop='r_hand'))
        node.on_skeleton(_skeleton(t + 1, body='noisy', drop='r_elbow'))   # 5 of 45
        node.on_skeleton(_skeleton(t + 1, body='good', drop='r_elbow'))    # 5 of 45
        node.housekeeping()
        h.spin(1.0, until=lambda: len(h.statuses('skeleton_ingest: body')) == 2)
        by_name = {s.name: s for s in h.statuses('skeleton_ingest: body')}
        noisy, good = by_name['skeleton_ingest: body noisy'], by_name['skeleton_ingest: body good']
        assert noisy.level == DiagnosticStatus.WARN and good.level == DiagnosticStatus.WARN
        values = {v.key: v.value for v in noisy.values}
        assert (values['frames'], values['rejected'], values['stale_stamp']) == ('45', '5', '4')
        assert '5 of 45 frames rejected' in noisy.message
        for k in range(40):                                         # a clean period
            t += 1 / 30
            node.on_skeleton(_skeleton(t + 1, body='good'))
        node.housekeeping()
        h.spin(1.0, until=lambda: any(
            s.level == DiagnosticStatus.OK for s in h.statuses('skeleton_ingest: body good')))
        (good,) = h.statuses('skeleton_ingest: body good')
        assert good.level == DiagnosticStatus.OK
    finally:
        h.close()


def test_ingest_publishes_ros4hri_joint_names(rclpy_context):
    from ocr_nodes.core.model.human_description import to_human_description
    from sensor_msgs.msg import JointState
    node = _ingest(joint_naming='ros4hri')
    h = Harness(node, {'js': (JointState, 'humans/bodies/ann/joint_states')})
    try:
        node.on_skeleton(_skeleton(5.0, body='ann'))
        h.spin(5.0, until=lambda: h.got['js'])
        for k in range(1, 4):
            node.on_skeleton(_skeleton(5.0 + k / 30, body='ann'))
        h.spin(5.0, until=lambda: len(h.got['js']) >= 4)
        js = h.got['js'][-1]
        assert list(js.name) == ['r_y_shoulder_ann', 'r_p_shoulder_ann', 'r_r_shoulder_ann',
                                 'r_elbow_ann']
        q = node.ingest.previous['ann'].q
        np.testing.assert_allclose(js.position, to_human_description(q), atol=1e-12)
        assert len(js.velocity) == 0
        from rclpy.parameter import Parameter
        node.set_parameters([Parameter('joint_naming', value='model')])
        node.on_skeleton(_skeleton(6.0, body='ann'))
        h.spin(5.0, until=lambda: h.got['js'][-1].name[0] == 'r_shoulder_z')
        assert list(h.got['js'][-1].name)[0] == 'r_shoulder_z'
    finally:
        h.close()


@pytest.fixture(scope='module')
def clean_frames():
    from ocr_msgs.msg import Skeleton3D
    from rclpy.serialization import deserialize_message
    return [deserialize_message(raw, Skeleton3D)
            for _, _, _, raw in bags.iter_messages(BAG, ['/skeleton'])][:40]


def _recognizer(**params):
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    from rclpy.parameter import Parameter
    params.setdefault('particles', 30)
    params.setdefault('diagnostics_period', 60.0)
    return RecognizerNode(parameter_overrides=[Parameter(k, value=v)
                                               for k, v in params.items()])


def _copy(msg, **header):
    from ocr_msgs.msg import Skeleton3D
    from ocr_nodes.ros.conversions import seconds_to_stamp, stamp_to_seconds
    from rclpy.serialization import deserialize_message, serialize_message
    out = deserialize_message(serialize_message(msg), Skeleton3D)
    if 'shift' in header:
        out.header.stamp = seconds_to_stamp(stamp_to_seconds(msg.header.stamp)
                                            + header['shift'])
    if 'at' in header:
        out.header.stamp = seconds_to_stamp(header['at'])
    if header.get('drop'):
        k = out.joint_names.index(header['drop'])
        del out.joint_names[k], out.positions[k]
        if out.confidences:
            del out.confidences[k]
    return out


def _stamps(posts, prediction_only=None):
    from ocr_nodes.ros.conversions import stamp_to_seconds
    return [stamp_to_seconds(p.header.stamp) for p in posts
            if prediction_only is None or p.prediction_only == prediction_only]


def test_recognizer_stamps_cannot_blind_a_body(clean_frames, rclpy_context):
    from ocr_msgs.msg import ModePosterior
    from ocr_nodes.ros.conversions import stamp_to_seconds
    node = _recognizer()
    h = Harness(node, {'post': (ModePosterior, 'mode_posterior')})
    try:
        frames = clean_frames
        t = [stamp_to_seconds(m.header.stamp) for m in frames]
        for m in frames[:5]:
            node.on_skeleton(m)
        node.on_skeleton(_copy(frames[5], at=2.15e9))               # stamped in 2038
        node.on_skeleton(_copy(frames[5], at=3.0))                  # stamped in 1970
        node.on_skeleton(_copy(frames[2], drop='r_hand'))           # old, missing a joint
        for m in frames[5:10]:
            node.on_skeleton(m)
        node.on_skeleton(_copy(frames[9], shift=0.07, drop='r_hand'))  # fresh, missing one
        node.on_skeleton(_copy(frames[4], shift=0.07, drop='r_hand'))  # old, missing one
        for m in frames[10:15]:
            node.on_skeleton(m)
        h.spin(5.0, until=lambda: len(h.got['post']) >= 16)
        h.spin(0.3)
        posts = h.got['post']
        assert _stamps(posts, prediction_only=False) == pytest.approx(t[:15], abs=1e-9)
        # the one prediction-only step is the fresh frame; none is older than the last
        # accepted frame before it
        assert _stamps(posts, prediction_only=True) == pytest.approx([t[9] + 0.07], abs=1e-9)
        stamps = _stamps(posts)
        assert stamps == sorted(stamps)
        assert node.gate.counts['clock_jump'] == 2
    finally:
        h.close()


def test_recognizer_restarts_a_looped_body_and_cleans_up_when_it_leaves(clean_frames,
                                                                        rclpy_context):
    from ocr_msgs.msg import ModePosterior
    from sensor_msgs.msg import JointState
    from visualization_msgs.msg import Marker, MarkerArray
    node = _recognizer(body_timeout=0.3)
    h = Harness(node, {'post': (ModePosterior, 'mode_posterior'),
                       'markers': (MarkerArray, 'recognizer/markers'),
                       'state': (JointState, 'humans/bodies/b0/estimated_joint_states')})
    try:
        frames = clean_frames
        for m in frames[:30]:
            node.on_skeleton(m)
        for m in frames[:8]:                           # bag_player --loop: the bag again
            node.on_skeleton(m)
        h.spin(5.0, until=lambda: len(h.got['post']) >= 36 and len(h.got['markers']) >= 36)
        posts = h.got['post']
        assert len(posts) == 36, len(posts)            # two frames lost, then it goes on
        assert posts[30].reinitialised and not any(p.reinitialised for p in posts[31:])
        assert node.stats['0']['restarts'] == 1 and node.gate.counts['restarts'] == 1
        from ocr_nodes.ros.conversions import stamp_to_seconds
        assert _stamps(posts[30:]) == [stamp_to_seconds(m.header.stamp) for m in frames[2:8]]
        marker = h.got['markers'][-1].markers[0]
        assert marker.header.frame_id == frames[0].header.frame_id == 'world'
        assert marker.ns == 'ocr/b0'
        lifetime = marker.lifetime.sec + 1e-9 * marker.lifetime.nanosec
        assert lifetime == pytest.approx(3 / 7, rel=0.05)        # three frames at 7 Hz
        assert h.got['state'], 'no estimated joint states'
        time.sleep(0.4)
        node.housekeeping()                            # the body left
        assert node.bodies == {} and node.gate.bodies == [] and len(node.topics) == 0
        h.spin(5.0, until=lambda: h.got['markers'][-1].markers[0].action == Marker.DELETEALL)
        last = h.got['markers'][-1].markers
        assert [(m.action, m.ns) for m in last] == [(Marker.DELETEALL, 'ocr/b0')]
        assert '/humans/bodies/b0/estimated_joint_states' not in dict(
            node.get_topic_names_and_types()) or not any(
            i.node_name == 'recognizer'
            for i in node.get_publishers_info_by_topic(
                '/humans/bodies/b0/estimated_joint_states'))
    finally:
        h.close()


def test_recognizer_parameters_refuse_bad_values_and_apply_good_ones(clean_frames,
                                                                     rclpy_context):
    from rclpy.parameter import Parameter
    node = _recognizer()
    try:
        for m in clean_frames[:3]:
            node.on_skeleton(m)
        assert node.bodies['0'].filter.n_particles == 30

        def set_one(name, value):
            (result,) = node.set_parameters([Parameter(name, value=value)])
            return result

        for name, value in (('particles', -5), ('particles', 0), ('nominal_rate', 0.0),
                            ('obs_std', float('nan')), ('mean_dwell_steps', 0.5),
                            ('velocity_window', -0.1), ('max_bodies', 0),
                            ('joint_naming', 'bogus'),
                            ('body_timeout', -1.0)):
            result = set_one(name, value)
            assert not result.successful, (name, value)
            assert name in result.reason, result.reason
        for name, value in (('side', 'l'), ('height', 1.6), ('seed', 3), ('body_id', 'x'),
                            ('input_queue_depth', 50), ('primitives_file', '/x.yaml')):
            result = set_one(name, value)
            assert not result.successful and 'read-only' in result.reason, (name, result)
        assert node.get_parameter('particles').value == 30
        assert set_one('particles', 50).successful
        assert node.config.n_particles == 50 and node.particles == 50
        assert node.bodies['0'].filter.n_particles == 50       # the body's filter restarted
        node.on_skeleton(clean_frames[3])
        assert node.stats['0']['reinitialised'] == 1
        assert set_one('max_bodies', 2).successful and node.gate.config.max_bodies == 2
        assert set_one('min_interval', 0.2).successful
        assert node.gate.config.min_interval_s == 0.2
        assert set_one('mean_dwell_steps', 20.0).successful
        assert node.config.mean_dwell_steps == 20.0
        assert set_one('mean_dwell_steps', 0.0).successful
        assert node.config.mean_dwell_steps is None
        # the hand's velocity observed: the bodies' filters restart on six components
        assert set_one('velocity_window', 0.13).successful
        assert node.bodies['0'].filter.noise.dim == 6
        assert set_one('min_interval', 0.003).successful
        before = dict(node.stats['0'])
        for m in clean_frames[4:8]:
            node.on_skeleton(m)
        st = node.stats['0']
        assert st['reinitialised'] == 2 and st['observations'] - before['observations'] == 4
        assert st['prediction_only'] == before['prediction_only']
    finally:
        node.destroy_node()


def test_estimator_parameters_and_failed_fits_on_diagnostics(tmp_path, rclpy_context):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from ocr_msgs.srv import FitCostWeights
    from ocr_nodes.ros.estimator_node import EstimatorNode
    from rclpy.parameter import Parameter
    node = EstimatorNode(parameter_overrides=[Parameter('bag_root', value=str(tmp_path)),
                                              Parameter('diagnostics_period', value=60.0)])
    h = Harness(node, {'diag': (DiagnosticArray, '/diagnostics')})
    try:
        for name, value in (('method', 'bogus'), ('default_height', 0.3),
                            ('default_mass', -3.0)):
            (result,) = node.set_parameters([Parameter(name, value=value)])
            assert not result.successful and name in result.reason, result
        (result,) = node.set_parameters([Parameter('bag_root', value='/')])
        assert not result.successful and 'read-only' in result.reason
        assert node.bag_root == str(tmp_path)
        (result,) = node.set_parameters([Parameter('method', value='kkt')])
        assert result.successful and node.method == 'kkt'
        (result,) = node.set_parameters([Parameter('default_height', value=1.6)])
        assert result.successful and node.default_height == 1.6
        (result,) = node.set_parameters([Parameter('default_height', value=0.0)])
        assert result.successful and node.default_height == 0.0    # from the track
        (result,) = node.set_parameters([Parameter('build_cluster_maps', value=True)])
        assert result.successful and node.build_maps is True
        node.publish_diagnostics()
        h.spin(2.0, until=lambda: h.statuses('estimator'))
        assert h.statuses('estimator')[0].level == DiagnosticStatus.OK
        request = FitCostWeights.Request(bag_path='missing', action='reach')
        assert not node.on_fit(request, FitCostWeights.Response()).success
        n = len(h.got['diag'])
        node.publish_diagnostics()
        h.spin(2.0, until=lambda: len(h.got['diag']) > n)
        (status,) = h.statuses('estimator')
        values = {v.key: v.value for v in status.values}
        assert status.level == DiagnosticStatus.ERROR, status
        assert (values['period_failed'], values['failed']) == ('1', '1')
        assert '1 of 1 requests failed' in status.message
        n = len(h.got['diag'])
        node.publish_diagnostics()                      # nothing failed since: OK again
        h.spin(2.0, until=lambda: len(h.got['diag']) > n)
        assert h.statuses('estimator')[0].level == DiagnosticStatus.OK
    finally:
        h.close()


@pytest.mark.parametrize('exe, override, message', [
    ('skeleton_ingest', 'marker_id_stride:=0', 'parameter marker_id_stride (range [1, 1e+06])'),
    ('skeleton_ingest', 'side:=x', "parameter side = 'x' is not one of 'r', 'l'"),
    ('skeleton_ingest', 'max_bodies:=0', 'parameter max_bodies (range'),
    ('skeleton_ingest', 'up:=[0.0, 0.0, 0.0]', 'parameter up = [0.0, 0.0, 0.0]: must be'),
    ('recognizer', 'nominal_rate:=0.0', 'parameter nominal_rate (range [0.1, 10000])'),
    ('recognizer', 'particles:=many', 'parameter particles (range [1, 1e+06]): Trying to set'),
    ('recognizer', 'height:=0.2', 'parameter height = 0.2: must be 0'),
    ('estimator', 'method:=bogus', "parameter method = 'bogus' is not one of"),
    ('estimator', 'bag_root:=/nonexistent/bags',
     "parameter bag_root = '/nonexistent/bags': not an existing directory")])
def test_bad_start_up_values_exit_2_with_the_reason(exe, override, message, ros_env):
    proc = subprocess.run([console_script(exe), '--ros-args', '-p', override], env=ros_env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f'{exe}: invalid configuration: {message}' in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr


def test_an_unknown_executor_exits_2_with_the_reason(ros_env):
    proc = subprocess.run([console_script('skeleton_ingest')],
                          env=dict(ros_env, OCR_EXECUTOR='fast'), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert ("skeleton_ingest: invalid configuration: OCR_EXECUTOR='fast': expected one of "
            'events, single') in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr
