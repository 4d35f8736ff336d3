"""ament-style lint tests: flake8 with the ament configuration, and pep257."""
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = pathlib.Path(sys.executable).parent
PATHS = ['ocr_nodes', 'test', 'scripts', 'setup.py', 'launch']


def _run(tool, paths):
    exe = BIN / tool
    if not exe.exists():
        pytest.fail(f'{tool} is not installed in {BIN} (run make setup)')
    proc = subprocess.run([str(exe), *[p for p in paths if (ROOT / p).exists()]],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    return proc.returncode, proc.stdout + proc.stderr


@pytest.mark.linter
def test_flake8():
    rc, out = _run('ament_flake8', PATHS)
    assert rc == 0, 'ament_flake8 found problems:\n' + out


@pytest.mark.linter
def test_pep257():
    rc, out = _run('ament_pep257', PATHS)
    assert rc == 0, 'ament_pep257 found problems:\n' + out
