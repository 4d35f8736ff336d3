"""
Rewrite the build-machine paths baked into the ROS 2 wheels' CMake export files.

The ros-jazzy-* wheels are built on a manylinux image whose Python lives in
/opt/python/cp311-cp311; their exported ``*.cmake`` files list that interpreter's include
directory and numpy's include directory, so CMake stops with "includes non-existent path".
This points them at the interpreter running this script. Idempotent.
"""
import pathlib
import sys
import sysconfig

import numpy

OLD_NUMPY = '/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include'
OLD_PY = '/opt/python/cp311-cp311/include/python3.11'


def main(prefix: str) -> int:
    new_py = sysconfig.get_paths()['include']
    new_np = numpy.get_include()
    changed = 0
    for path in pathlib.Path(prefix, 'share').rglob('*.cmake'):
        text = path.read_text()
        if OLD_NUMPY in text or OLD_PY in text:
            path.write_text(text.replace(OLD_NUMPY, new_np).replace(OLD_PY, new_py))
            changed += 1
    print(f'fix_wheel_cmake: rewrote {changed} file(s)')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1]))
