#!/usr/bin/env bash
# Create .venv42: Blender 4.2 LTS as a Python module, used by tests/test_blender42.py to check that
# the add-on registers and builds its objects on the oldest Blender we support. Idempotent; a
# failed install stops here with pip's own error. bpy 4.2 is built against numpy 1.x and needs
# Python 3.11 (as Blender 4.2 ships). No torch here: this is also "a Python with bpy but no torch",
# as Blender's own is.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
BPY42=${BPY42_VERSION:-4.2.*}
if [ ! -x .venv42/bin/python ]; then
  "$PY" -m venv .venv42
fi
VPY=.venv42/bin/python
if ! $VPY -c "import bpy, sys; sys.exit(0 if bpy.app.version[:2] == (4, 2) else 1)" 2>/dev/null; then
  $VPY -m pip install -q --disable-pip-version-check "bpy==$BPY42" "numpy<2"
fi
$VPY -c "import bpy, numpy; print('setup42 ok: bpy', bpy.app.version_string, '| numpy', numpy.__version__)"
