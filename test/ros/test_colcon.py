"""The ROS-workspace way: ``colcon build`` of ocr_nodes + ocr_msgs in a fresh workspace."""
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
VENV = pathlib.Path(sys.executable).parent.parent
EXES = ('skeleton_ingest', 'recognizer', 'estimator', 'bag_player', 'ocr')


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'ocr_nodes'
    files = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard'],
                           cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for f in files:
        if (ROOT / f).is_file():
            (src / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, src / f)
    env = dict(os.environ, AMENT_PREFIX_PATH=str(VENV), CMAKE_PREFIX_PATH=str(VENV))
    proc = subprocess.run(
        [str(VENV / 'bin' / 'colcon'), 'build', '--base-paths', 'src/ocr_nodes',
         'src/ocr_nodes/msg_defs', '--cmake-args', f'-DPython3_EXECUTABLE={sys.executable}',
         '-DBUILD_TESTING=OFF'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return ws


def test_both_packages_built(workspace):
    assert (workspace / 'install' / 'ocr_msgs' / 'share' / 'ocr_msgs' / 'msg' /
            'Skeleton3D.msg').is_file()
    assert (workspace / 'install' / 'ocr_nodes' / 'share' / 'ocr_nodes' /
            'package.xml').is_file()
    assert (workspace / 'install' / 'setup.bash').is_file()


def test_console_scripts_land_where_ros2_run_looks(workspace):
    lib = workspace / 'install' / 'ocr_nodes' / 'lib' / 'ocr_nodes'
    for exe in EXES:
        assert (lib / exe).is_file() and os.access(lib / exe, os.X_OK), exe


def test_installed_executable_runs_from_the_workspace(workspace, ros_env):
    lib = workspace / 'install' / 'ocr_nodes' / 'lib' / 'ocr_nodes'
    script = (f'source {workspace}/install/setup.bash && '
              f'{sys.executable} -c "import ocr_nodes, ocr_msgs.msg; '
              f'print(ocr_nodes.__file__); print(ocr_msgs.msg.__file__)" && '
              f'{lib}/bag_player --help')
    proc = subprocess.run(['bash', '-c', script], cwd=workspace, env=ros_env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    pkg_file, msg_file = proc.stdout.splitlines()[:2]
    assert pkg_file.startswith(str(workspace / 'install' / 'ocr_nodes'))
    assert msg_file.startswith(str(workspace / 'install' / 'ocr_msgs'))
    assert 'rosbag2 player' in proc.stdout
