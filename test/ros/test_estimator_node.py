"""The estimator node over real DDS: refusals, bad bags, concurrency, and a real fit."""
import subprocess
import time

from conftest import console_script, fit_service_client
import numpy as np
from ocr_nodes.core.files import bags
import pytest

pytestmark = pytest.mark.ros


@pytest.fixture(scope='module')
def bag_root(tmp_path_factory):
    root = tmp_path_factory.mktemp('bag_root')
    outside = tmp_path_factory.mktemp('outside')
    t = np.arange(60) / 30.0
    joints = {'r_shoulder': np.zeros((60, 3)), 'r_elbow': np.zeros((60, 3)),
              'r_hand': np.zeros((60, 3))}
    bags.write_skeleton_bag(outside / 'secret', t, joints)
    (root / 'escape').symlink_to(outside / 'secret')
    bags.write_skeleton_bag(root / 'few', t[:3], {k: v[:3] for k, v in joints.items()})
    bags.write_skeleton_bag(root / 'labels_only', t, joints, labels=['a'] * 60)
    (root / 'corrupt').mkdir()
    (root / 'corrupt' / 'metadata.yaml').write_text('rosbag2_bagfile_information: [garbage')
    (root / 'empty').mkdir()
    bags.write_skeleton_bag(root / 'truncated', t, joints)
    db = next((root / 'truncated').glob('*.db3'))
    db.write_bytes(db.read_bytes()[:300])
    return root, outside


@pytest.fixture(scope='module')
def estimator(bag_root, ros_env):
    root, _ = bag_root
    proc = subprocess.Popen([console_script('estimator'), '--ros-args',
                             '-p', f'bag_root:={root}'], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    proc.wait(timeout=20)


@pytest.fixture(scope='module')
def client(estimator):
    yield from fit_service_client('estimator_test', 30.0)


def _request(**kw):
    from ocr_msgs.srv import FitCostWeights
    req = FitCostWeights.Request()
    req.action = 'reach'
    req.target.x, req.target.y, req.target.z = 0.45, -0.1, -0.2
    for k, v in kw.items():
        setattr(req, k, v)
    return req


def _call_many(client, requests, timeout=120.0):
    import rclpy
    node, cli = client
    futures = [cli.call_async(r) for r in requests]
    deadline = time.monotonic() + timeout
    while not all(f.done() for f in futures) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    assert all(f.done() for f in futures), 'estimator did not answer every request'
    return [f.result() for f in futures]


@pytest.mark.parametrize('kw, why', [
    ({'bag_path': ''}, 'empty'),
    ({'bag_path': '../outside/secret'}, r'\.\.'),
    ({'bag_path': '/etc'}, 'outside bag_root'),
    ({'bag_path': 'escape'}, 'outside bag_root'),
    ({'bag_path': 'missing'}, 'not found'),
    ({'bag_path': 'corrupt'}, 'cannot open'),
    ({'bag_path': 'empty'}, 'cannot open'),
    ({'bag_path': 'truncated'}, 'corrupt|cannot open'),
    ({'bag_path': 'few', 'action': 'wave'}, 'unknown action'),
    ({'bag_path': 'few', 'topic': '/nope'}, 'not in bag'),
    ({'bag_path': 'labels_only', 'topic': '/skeleton/ground_truth'}, 'has type'),
    ({'bag_path': 'few'}, 'frames'),
])
def test_bad_requests_are_refused_with_a_reason(client, estimator, kw, why):
    import re
    (res,) = _call_many(client, [_request(**kw)])
    assert not res.success
    assert re.search(why, res.message), res.message
    assert estimator.poll() is None, 'estimator died on a bad request'


def test_service_fit_equals_cli_fit_and_recovers_weights(bag_root, client, estimator,
                                                         ros_env):
    import json
    root, _ = bag_root
    target = ['0.35', '-0.1', '-0.25']
    sim = subprocess.run([console_script('ocr'), 'simulate', 'reach', '--log-wp', '3',
                          '--log-wv', '2', '--target', *target, '--bag', str(root / 'sim'),
                          '--rate', '60'],
                         env=ros_env, capture_output=True, text=True, timeout=300)
    assert sim.returncode == 0, sim.stderr
    cli = subprocess.run([console_script('ocr'), 'fit', str(root / 'sim'), '--action', 'reach',
                          '--target', *target, '--json'],
                         env=ros_env, capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0, cli.stderr
    ref = json.loads(cli.stdout)
    req = _request(bag_path='sim')
    req.target.x, req.target.y, req.target.z = (float(v) for v in target)
    (res,) = _call_many(client, [req])
    assert res.success, res.message
    assert res.log10_wp == pytest.approx(ref['log10_wp'], abs=1e-9)
    assert res.log10_wv == pytest.approx(ref['log10_wv'], abs=1e-9)
    assert res.cluster == (ref['cluster'] if ref['cluster'] is not None else -1)
    assert res.residual_costate == pytest.approx(ref['residuals']['costate'], rel=1e-6,
                                                 abs=1e-12)
    from ocr_nodes.core.ocp.clusters import lookup_cluster
    assert res.cluster == lookup_cluster('reach', 3.0, 2.0), (res.log10_wp, res.log10_wv)
    assert abs(res.log10_wp - 3.0) < 0.3, (res.log10_wp, res.log10_wv)
    assert res.frames > 20 and res.tf > 0.3


def test_ten_concurrent_calls_all_answered(bag_root, client, estimator):
    # runs after the fit test above has written the simulated bag 'sim' into bag_root
    root, _ = bag_root
    assert (root / 'sim').is_dir()
    good = _request(bag_path='sim')
    good.target.x, good.target.y, good.target.z = 0.35, -0.1, -0.25
    reqs = [good, _request(bag_path='missing'), good, _request(bag_path='escape'),
            _request(bag_path='corrupt'), good, _request(bag_path='few'),
            _request(bag_path='truncated'), good, _request(bag_path='empty')]
    results = _call_many(client, reqs, timeout=300)
    assert [r.success for r in results] == [r is good for r in reqs]
    fits = [r for r in results if r.success]
    assert len({(r.log10_wp, r.log10_wv) for r in fits}) == 1   # same bag, same answer
    assert estimator.poll() is None


def test_twenty_concurrent_requests_get_twenty_identical_answers(bag_root, client, estimator):
    # 5 simultaneous first requests once crashed the node (segfault in the solvers shared
    # between threads), concurrent fits of one segment differed (a wall-clock budget) and
    # beyond ~11 requests the rest waited forever: every request must be answered, alike
    root, _ = bag_root
    assert (root / 'sim').is_dir()
    good = _request(bag_path='sim', height=1.75, mass=71.0)   # solvers not built yet
    good.target.x, good.target.y, good.target.z = 0.35, -0.1, -0.25
    results = _call_many(client, [good] * 20, timeout=300)
    assert all(r.success for r in results), [r.message for r in results if not r.success]
    assert len({(r.log10_wp, r.log10_wv, r.solves, r.segment_start) for r in results}) == 1
    assert results[0].movements_found == 1 and results[0].converged
    assert estimator.poll() is None


def test_the_response_names_the_movement_fitted(bag_root, client, estimator):
    root, _ = bag_root
    req = _request(bag_path='sim', movement='window')
    req.target.x, req.target.y, req.target.z = 0.35, -0.1, -0.25
    whole, = _call_many(client, [req])
    auto, = _call_many(client, [_request(bag_path='sim', movement='')])
    assert whole.segment_start <= auto.segment_start
    bad, = _call_many(client, [_request(bag_path='sim', movement='third')])
    assert not bad.success and 'movement' in bad.message
