#!/usr/bin/env bash
# Create .venv with everything this project needs (idempotent): the worker's pinned set
# (unik3d_blender/worker/runtime/requirements.txt, the same list the add-on's managed runtime installs)
# plus the development tools. torch is pinned there, so pip never resolves a multi-GB CUDA build.
# A failed install stops here with pip's own error on the terminal.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
VPY=.venv/bin/python
PIP=("$VPY" -m pip install -q --disable-pip-version-check)
"${PIP[@]}" --upgrade pip
"${PIP[@]}" -r unik3d_blender/worker/runtime/requirements.txt -r scripts/requirements-dev.txt
$VPY -c "import torch, bpy, numpy, PIL, safetensors; print('setup ok: torch', torch.__version__, '| bpy', bpy.app.version_string)"
