"""The shipped YAML parameter files load into the nodes and name only declared parameters."""
import pathlib

import pytest
import yaml

CONFIG = pathlib.Path(__file__).resolve().parents[2] / 'config'
#: recognizer.yaml key -> RecognizerConfig field (0 in the file stands for the field's None)
RECOGNIZER_CONFIG_KEYS = {'particles': 'n_particles', 'obs_std': 'obs_std_m',
                          'process_std_q': 'process_std_q', 'process_std_qd': 'process_std_qd',
                          'mean_dwell_steps': 'mean_dwell_steps', 'height': 'height_m',
                          'mass': 'mass_kg', 'nominal_rate': 'nominal_rate_hz'}

pytestmark = pytest.mark.ros


def _params(name):
    return yaml.safe_load((CONFIG / f'{name}.yaml').read_text())[name]['ros__parameters']


def _node_class(name):
    if name == 'estimator':
        from ocr_nodes.ros.estimator_node import EstimatorNode
        return EstimatorNode
    if name == 'skeleton_ingest':
        from ocr_nodes.ros.skeleton_ingest_node import SkeletonIngestNode
        return SkeletonIngestNode
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    return RecognizerNode


@pytest.mark.parametrize('name', ['estimator', 'skeleton_ingest', 'recognizer'])
def test_params_file_matches_declared_parameters(name, tmp_path):
    import rclpy
    path = CONFIG / f'{name}.yaml'
    params = _params(name)
    if name == 'estimator':
        params['bag_root'] = str(tmp_path)
        path = tmp_path / 'estimator.yaml'
        path.write_text(yaml.safe_dump({name: {'ros__parameters': params}}))
    if name == 'recognizer':
        params['particles'] = 20   # construction builds the solvers; keep the filter small
        path = tmp_path / 'recognizer.yaml'
        path.write_text(yaml.safe_dump({name: {'ros__parameters': params}}))
    rclpy.init(args=['--ros-args', '--params-file', str(path)])
    try:
        node = _node_class(name)()
        try:
            declared = set(node._parameters) - {'use_sim_time', 'start_type_description_service'}
            assert set(params) == declared, (set(params) ^ declared)
            for key, value in params.items():
                got = node.get_parameter(key).value
                assert list(got) == value if isinstance(value, list) else got == value, key
            if name == 'recognizer':
                # the shipped values give the recognizer its defaults
                from dataclasses import replace

                from ocr_nodes.core.recognition.recognizer import RecognizerConfig
                assert replace(node.config, n_particles=RecognizerConfig.n_particles) == \
                    RecognizerConfig()
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_recognizer_params_file_holds_the_recognizer_config_defaults():
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    params, defaults = _params('recognizer'), RecognizerConfig()
    for key, field in RECOGNIZER_CONFIG_KEYS.items():
        default = getattr(defaults, field)
        assert params[key] == (0.0 if default is None else default), key


def test_recognizer_node_defaults_are_the_params_file_values():
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    import rclpy
    params = _params('recognizer')
    rclpy.init(args=['--ros-args', '-p', 'particles:=20'])
    try:
        node = RecognizerNode()
        try:
            for key, value in params.items():
                if key != 'particles':
                    assert node.get_parameter(key).value == value, key
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_numeric_body_id_on_the_command_line_is_the_id_text():
    # `ros2 run ocr_nodes recognizer --ros-args -p body_id:=0` gives an integer parameter
    from ocr_nodes.ros.recognizer_node import RecognizerNode
    import rclpy
    rclpy.init(args=['--ros-args', '-p', 'body_id:=0', '-p', 'particles:=20'])
    try:
        node = RecognizerNode()
        try:
            assert node.body_filter == '0'
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


@pytest.mark.parametrize('override, message', [
    ('mean_dwell_steps:=0.5', 'mean_dwell_steps (tau) must be a finite number > 1'),
    ('particles:=0', 'n_particles must be >= 1')])
def test_node_with_an_invalid_parameter_exits_with_a_message(override, message, ros_env):
    import subprocess

    from conftest import console_script
    proc = subprocess.run([console_script('recognizer'), '--ros-args', '-p', override],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert 'recognizer: invalid configuration: ' + message in proc.stderr
    assert 'Traceback' not in proc.stderr


def test_estimator_params_file_has_the_core_defaults():
    # the subject and the method are written once, in the ioc room; the shipped YAML
    # must repeat them as they are there
    from ocr_nodes.core.ioc import defaults
    params = yaml.safe_load((CONFIG / 'estimator.yaml').read_text())['estimator'][
        'ros__parameters']
    assert params['default_height'] == defaults.FIT_HEIGHT_M
    assert params['default_mass'] == defaults.DEFAULT_MASS_KG
    assert params['method'] == defaults.DEFAULT_METHOD
    assert defaults.DEFAULT_METHOD in defaults.METHODS
