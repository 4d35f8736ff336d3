"""package.xml names what the code imports (rosdep would miss the rest), setup.py ships files."""
import ast
import glob
import pathlib
import re
import sys
import xml.etree.ElementTree as ET

ROOT = pathlib.Path(__file__).resolve().parents[2]
#: third-party module -> rosdep key (or ROS package) that provides it
KEYS = {'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
        'matplotlib': 'python3-matplotlib', 'sklearn': 'python3-sklearn',
        'casadi': 'casadi-pip', 'pinocchio': 'pinocchio'}


def _imports():
    mods = set()
    files = list((ROOT / 'ocr_nodes').rglob('*.py')) + list((ROOT / 'launch').glob('*.py'))
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                mods.update(a.name.split('.')[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                mods.add(node.module.split('.')[0])
    return {m for m in mods if m not in sys.stdlib_module_names and m != 'ocr_nodes'}


def test_every_imported_package_is_an_exec_depend():
    xml_text = (ROOT / 'package.xml').read_text()
    root = ET.fromstring(xml_text)
    deps = {e.text for e in root if e.tag in ('exec_depend', 'depend')}
    listed = re.search(r'no-rosdep-key:([^\n]*)-->', xml_text).group(1)
    without_key = set(re.findall(r'\w+', listed))
    missing = sorted(m for m in _imports()
                     if KEYS.get(m, m) not in deps and m not in without_key)
    assert not missing, f'imported but not in package.xml: {missing}'
    assert 'rosbags' in without_key and 'threadpoolctl' in without_key
    readme = (ROOT / 'README.md').read_text()
    for module in without_key:          # the README says how to install them
        assert re.search(rf'pip install [^`\n]*\b{module}\b', readme), module


def test_setup_data_files_patterns_match_files():
    setup = (ROOT / 'setup.py').read_text()
    patterns = re.findall(r"glob\('([^']+)'\)", setup)
    assert patterns, 'no data_files globs found'
    for pattern in patterns:
        assert glob.glob(str(ROOT / pattern)), f'setup.py pattern {pattern!r} matches nothing'
