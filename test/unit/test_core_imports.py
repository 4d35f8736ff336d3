"""The numerical core never imports rclpy or ROS message packages."""
import pathlib
import subprocess
import sys

CORE = pathlib.Path(__file__).resolve().parents[2] / 'ocr_nodes' / 'core'


def test_importing_every_core_module_loads_no_ros():
    modules = sorted('.'.join(p.relative_to(CORE).with_suffix('').parts)
                     for p in CORE.rglob('*.py') if p.stem != '__init__')
    code = (
        'import importlib, sys\n'
        f'for m in {modules!r}:\n'
        '    importlib.import_module("ocr_nodes.core." + m)\n'
        'bad = sorted(k for k in sys.modules if k.split(".")[0] in '
        '("rclpy", "rosidl_runtime_py", "ocr_msgs", "sensor_msgs", "std_msgs", '
        '"geometry_msgs", "visualization_msgs", "diagnostic_msgs"))\n'
        'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '', f'core loaded ROS modules: {out.stdout}'
    assert 'files.bags' in modules and 'recognition.recognizer' in modules
