#!/usr/bin/env bash
# Idempotent set-up of everything ocr_nodes needs, into ./.venv:
#   1. a Python 3.11 virtual environment with ROS 2 Jazzy core (PyPI wheels), casadi, pin,
#      rosbags, numpy and the build/test tools, at the versions pinned in constraints.txt;
#   2. the one fix the ROS wheels need before CMake can build interfaces: their exported
#      .cmake files name the wheel-build machine's Python include and numpy include dirs;
#   3. the interface package msg_defs/ (ocr_msgs) built with ament_cmake + rosidl into the
#      venv prefix;
#   4. this package installed editable.
# Each step is skipped when its inputs have not changed (stamp files in .venv/.stamps),
# so a second run on a ready machine takes a second or two.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=$ROOT/.venv
STAMPS=$VENV/.stamps

PY=${PYTHON:-}
if [ -z "$PY" ]; then
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null 2>&1 && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then
      PY=$c; break
    fi
  done
fi
if [ -z "$PY" ]; then
  echo "setup: the ROS 2 Jazzy PyPI wheels need CPython 3.11; none found (set PYTHON=...)" >&2
  exit 1
fi

hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -c1-16; }
stamp_ok() { [ -f "$STAMPS/$1" ] && [ "$(cat "$STAMPS/$1")" = "$2" ]; }
stamp_set() { mkdir -p "$STAMPS"; echo "$2" > "$STAMPS/$1"; }

# 1. venv + pinned packages
req_hash=$(hash_of requirements.txt constraints.txt)
if ! stamp_ok packages "$req_hash"; then
  echo "setup: installing pinned packages into .venv (first run: about a minute)"
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -c constraints.txt -r requirements.txt
  rm -f "$STAMPS/cmakefix" "$STAMPS/msgs" "$STAMPS/package"
  stamp_set packages "$req_hash"
fi
PYBIN=$VENV/bin/python

# 2. point the wheels' exported CMake files at this interpreter's include dirs
if ! stamp_ok cmakefix "$req_hash"; then
  "$PYBIN" "$ROOT/scripts/fix_wheel_cmake.py" "$VENV"
  stamp_set cmakefix "$req_hash"
fi

# 3. msg_defs/ -> ocr_msgs, built with CMake into the venv prefix
msg_hash=$(hash_of $(find msg_defs -type f | sort) "$STAMPS/packages")
if ! stamp_ok msgs "$msg_hash"; then
  echo "setup: building msg_defs (ocr_msgs) with ament_cmake/rosidl"
  rm -rf build/msg_defs; mkdir -p build
  export AMENT_PREFIX_PATH=$VENV CMAKE_PREFIX_PATH=$VENV
  cmake -S msg_defs -B build/msg_defs -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
        -DPython3_EXECUTABLE="$PYBIN" -DBUILD_TESTING=OFF > build/msg_defs.log 2>&1 \
    || { cat build/msg_defs.log; exit 1; }
  cmake --build build/msg_defs -j2 >> build/msg_defs.log 2>&1 || { tail -50 build/msg_defs.log; exit 1; }
  cmake --install build/msg_defs >> build/msg_defs.log 2>&1 || { tail -50 build/msg_defs.log; exit 1; }
  "$PYBIN" -c "from ocr_msgs.msg import Skeleton3D, ModePosterior; from ocr_msgs.srv import FitCostWeights"
  stamp_set msgs "$msg_hash"
fi

# 4. this package, editable
pkg_hash=$(hash_of setup.py setup.cfg package.xml "$STAMPS/packages")
if ! stamp_ok package "$pkg_hash"; then
  "$PYBIN" -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
  # the console scripts land where `ros2 run` looks (setup.cfg); expose the CLI on PATH too
  ln -sf ../lib/ocr_nodes/ocr "$VENV/bin/ocr"
  stamp_set package "$pkg_hash"
fi
echo "setup: ready ($VENV)"
