"""The shipped YAML parameter files load into the nodes and name only declared parameters."""
import pathlib

import pytest
import yaml

CONFIG = pathlib.Path(__file__).resolve().parents[2] / 'config'
#: recognizer.yaml key -> RecognizerConfig field (0 in the file stands for the field's None)
RECOGNIZER_CONFIG_KEYS = {'particles': 'n_particles', 'obs_std': 'obs_std_m',
                          'process_std_q': 'process_std_q', 'process_std_qd': 'process_std_qd',
                          'mean_dwell_steps': 'mean_dwell_steps', 'height': 'height_m',
                          'mass': 'mass_kg', 'nominal_rate': 'nominal_rate_hz',
                          'rest_mode': 'rest_mode', 'plan_path': 'plan_path',
                          'likelihood': 'likelihood', 'mode_proposal': 'mode_proposal',
                          'velocity_window': 'velocity_window_s',
                          'solver_threads': 'solver_threads',
                          'max_fold': 'max_fold_frames', 'min_particles': 'min_particles'}

pytestmark = pytest.mark.ros


def _params(name):
    return yaml.safe_load((CONFIG / f'{name}.yaml').read_text())['/**']['ros__parameters']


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
        path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
    if name == 'recognizer':
        params['particles'] = 20   # construction builds the solvers; keep the filter small
        path = tmp_path / 'recognizer.yaml'
        path.write_text(yaml.safe_dump({'/**': {'ros__parameters': params}}))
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
    ('mean_dwell_steps:=0.5', 'parameter mean_dwell_steps = 0.5: tau must be 0'),
    ('particles:=0', 'parameter particles (range [1, 1e+06])')])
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
    params = _params('estimator')
    assert params['default_height'] == defaults.FIT_HEIGHT_M
    assert params['default_mass'] == defaults.DEFAULT_MASS_KG
    assert params['method'] == defaults.DEFAULT_METHOD
    assert defaults.DEFAULT_METHOD in defaults.METHODS


def test_shipped_files_reach_nodes_in_a_namespace(tmp_path):
    # the README's one-recognizer-per-body recipe runs nodes under -r __ns:=/lab1; files
    # keyed on the plain node name were ignored there
    import rclpy
    from ocr_nodes.ros.skeleton_ingest_node import SkeletonIngestNode
    changed = dict(_params('skeleton_ingest'), min_confidence=0.37, max_bodies=3)
    path = tmp_path / 'ingest.yaml'
    text = (CONFIG / 'skeleton_ingest.yaml').read_text()
    path.write_text(text.replace('min_confidence: 0.1', 'min_confidence: 0.37')
                    .replace('max_bodies: 32', 'max_bodies: 3'))
    rclpy.init(args=['--ros-args', '--params-file', str(path), '-r', '__ns:=/lab1'])
    try:
        node = SkeletonIngestNode()
        try:
            assert node.get_fully_qualified_name() == '/lab1/skeleton_ingest'
            for key in ('min_confidence', 'max_bodies'):
                assert node.get_parameter(key).value == changed[key], key
            assert node.gate.config.min_confidence == 0.37 and node.gate.config.max_bodies == 3
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown()


def test_gate_params_in_the_files_are_the_gate_config_defaults():
    # written once, in GateConfig; the nodes and the files read it
    from ocr_nodes.core.tracking.skeleton import GateConfig
    gate = GateConfig()
    ingest, recognizer = _params('skeleton_ingest'), _params('recognizer')
    assert ingest['max_abs_coordinate'] == gate.max_abs_coordinate_m
    assert ingest['min_confidence'] == gate.min_confidence
    assert ingest['min_interval'] == gate.min_interval_s
    assert ingest['max_bodies'] == gate.max_bodies
    assert ingest['max_clock_jump'] == recognizer['max_clock_jump'] == gate.max_clock_jump_s
