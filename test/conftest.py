"""
Test session set-up: keep DDS on this machine and isolate each test run.

Every ROS test talks over real Fast DDS on loopback only
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) in a ROS domain chosen for this pytest
session, so two runs on one machine never see each other. Child processes inherit both.
"""
import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
VENV_BIN = pathlib.Path(sys.executable).parent


def _domain_id():
    # 1..100 are valid Fast DDS domains on Linux (port arithmetic); avoid the default 0.
    return str(1 + (os.getpid() % 100))


os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('OCR_TEST_DOMAIN_ID', _domain_id())
os.environ['ROS_DOMAIN_ID'] = os.environ['OCR_TEST_DOMAIN_ID']
os.environ.pop('ROS_STATIC_PEERS', None)


def pytest_configure(config):
    config.addinivalue_line('markers', 'ros: test uses rclpy and DDS (loopback only)')
    config.addinivalue_line('markers', 'linter: ament-style lint test')


@pytest.fixture(scope='session')
def ros_env():
    """Environment for child processes that run ROS nodes (loopback-only DDS)."""
    env = dict(os.environ)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = os.environ['ROS_DOMAIN_ID']
    env['PYTHONUNBUFFERED'] = '1'
    return env


@pytest.fixture
def rclpy_context():
    """Initialise rclpy (default context) for one test and shut it down afterwards."""
    import rclpy
    rclpy.init()
    yield rclpy.get_default_context()
    rclpy.try_shutdown()


def fit_service_client(node_name, timeout_s):
    """
    Yield (node, client) of ``fit_cost_weights`` once the estimator serves it.

    For a module-scoped fixture of a test that runs an estimator process: rclpy is
    initialised here and shut down after the module.
    """
    from ocr_msgs.srv import FitCostWeights
    import rclpy
    rclpy.init()
    node = rclpy.create_node(node_name)
    cli = node.create_client(FitCostWeights, 'fit_cost_weights')
    assert cli.wait_for_service(timeout_sec=timeout_s), 'estimator did not come up'
    yield node, cli
    node.destroy_node()
    rclpy.try_shutdown()


def console_script(name):
    """Path of an installed console script, where ``ros2 run ocr_nodes <name>`` finds it."""
    for base in (VENV_BIN.parent / 'lib' / 'ocr_nodes', VENV_BIN):
        p = base / name
        if p.exists():
            return str(p)
    raise FileNotFoundError(f'console script {name} not installed (run make setup)')
