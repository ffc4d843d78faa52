"""The image command line as a subprocess, as a user runs it: `python -m unik3d_blender ...` from
the repository, its temp files in a folder of the test's own (so that leftovers can be seen), the
worker on `python` (this interpreter, which has torch)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_cli(args: list, tmp: Path, python: str | os.PathLike = sys.executable) -> subprocess.CompletedProcess:
    tmp.mkdir(exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmp))
    env.pop("UNIK3D_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "unik3d_blender", *map(str, args), "--python", str(python)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
