"""The estimator node with ``scheduler`` set: the fits run on an existing Dask cluster."""
import contextlib
import io
import json
import subprocess
import time

from conftest import console_script, fit_service_client
import pytest

pytestmark = pytest.mark.ros

TARGET = (0.35, -0.1, -0.25)


@pytest.fixture(scope='module')
def bag_root(tmp_path_factory):
    from ocr_nodes.cli import main
    root = tmp_path_factory.mktemp('bag_root')
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(['simulate', 'reach', '--log-wp', '2.5', '--log-wv', '1.5', '--target',
                     *map(str, TARGET), '--bag', str(root / 'sim'), '--hold', '0',
                     '--json']) == 0
    return root, json.loads(out.getvalue())['tf']


@pytest.fixture(scope='module')
def cluster():
    """Start a one-worker Dask cluster on loopback, standing for a lab's cluster."""
    from distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, host='127.0.0.1',
                      dashboard_address=None) as local:
        yield local.scheduler_address


@pytest.fixture(scope='module')
def estimator(bag_root, cluster, ros_env):
    root, _ = bag_root
    proc = subprocess.Popen([console_script('estimator'), '--ros-args',
                             '-p', f'bag_root:={root}', '-p', f'scheduler:={cluster}',
                             '-p', 'method:=cubic'], env=ros_env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    yield proc
    proc.terminate()
    proc.wait(timeout=20)


@pytest.fixture(scope='module')
def client(estimator):
    yield from fit_service_client('estimator_scheduler_test', 60.0)


def _call(client, bag_path, end=0.0, movement=''):
    from ocr_msgs.srv import FitCostWeights
    import rclpy
    node, cli = client
    req = FitCostWeights.Request(bag_path=bag_path, action='reach', end_time=float(end),
                                 movement=movement)
    req.target.x, req.target.y, req.target.z = TARGET
    future = cli.call_async(req)
    deadline = time.monotonic() + 120.0
    while not future.done() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    assert future.done(), 'estimator did not answer'
    return future.result()


def test_fits_run_on_the_cluster_with_the_local_answer(bag_root, client, estimator):
    from ocr_nodes.core.ioc import batch
    root, tf = bag_root
    # the bag cut to the motion and fitted as one movement: cubic is exact with the cut's t_f
    res = _call(client, 'sim', end=tf, movement='window')
    assert res.success, res.message
    local = batch.fit_row({'row': 0, 'bag_path': str(root / 'sim'), 'action': 'reach',
                           'target_x': TARGET[0], 'target_y': TARGET[1],
                           'target_z': TARGET[2], 'end': tf, 'movement': 'window',
                           'method': 'cubic'})[0]
    assert res.log10_wp == pytest.approx(local['log10_wp'], abs=1e-12)
    assert res.log10_wv == pytest.approx(local['log10_wv'], abs=1e-12)
    assert abs(res.log10_wp - 2.5) < 2e-3 and res.tf == pytest.approx(tf)
    assert res.cluster == local['cluster'] and res.frames == local['frames']
    assert (res.segment_start, res.segment_end) == (local['segment_start'],
                                                    local['segment_end'])
    assert res.subject_height == local['model_height'] and res.movements_found == 1
    # the movement found in the whole bag, as the node would fit it itself
    auto = _call(client, 'sim')
    assert auto.movements_found == 1 and auto.segment_start == 0.0
    # the node still refuses paths outside bag_root; the worker reports a missing bag
    refused = _call(client, '../elsewhere')
    assert not refused.success and '..' in refused.message
    missing = _call(client, 'missing')
    assert not missing.success and 'bag not found' in missing.message
    assert estimator.poll() is None
    estimator.terminate()
    log = estimator.communicate(timeout=20)[0]
    assert 'fits run on cluster at tcp://127.0.0.1:' in log
