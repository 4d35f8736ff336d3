"""
The launch file names real executables and shipped parameter files.

``launch``/``launch_ros`` are not available as wheels, so the file is checked statically
here; on a Jazzy install ``ros2 launch ocr_nodes ocr.launch.py`` runs it.
"""
import ast
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]
LAUNCH = ROOT / 'launch' / 'ocr.launch.py'


def _calls(tree, name):
    return [n for n in ast.walk(tree) if isinstance(n, ast.Call)
            and getattr(n.func, 'id', getattr(n.func, 'attr', None)) == name]


def test_launch_nodes_are_console_scripts_with_param_files():
    tree = ast.parse(LAUNCH.read_text())
    setup = (ROOT / 'setup.py').read_text()
    scripts = set(re.findall(r"'(\w+) = ocr_nodes\.", setup))
    nodes = _calls(tree, 'Node')
    assert len(nodes) == 3
    for call in nodes:
        kw = {k.arg: k.value for k in call.keywords}
        assert kw['package'].value == 'ocr_nodes'
        exe = kw['executable'].value
        assert exe in scripts, exe
        files = [c.args[-1].value for c in _calls(kw['parameters'], 'join')]
        assert files == [f'{exe}.yaml']
        assert (ROOT / 'config' / files[0]).is_file()
    assert "glob('launch/*.py')" in setup        # installed via data_files
