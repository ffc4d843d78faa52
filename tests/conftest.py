"""Shared pytest fixtures. Tests that need ../shared (the official reference) skip without it."""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("UNIK3D_SHARED", ROOT.parent / "shared" / "unik3d"))

if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PY42 = ROOT / ".venv42" / "bin" / "python"   # bpy 4.2 LTS, made by scripts/setup42.sh


@pytest.fixture(scope="session")
def run42():
    """Runs a script in Blender 4.2 LTS (`.venv42`) as `python -c SCRIPT ROOT ARGS...` and returns
    the JSON it printed after "RESULT "; skips when the venv is absent."""
    import json
    import subprocess
    if not PY42.exists():
        pytest.skip(".venv42 not found: run scripts/setup42.sh to test Blender 4.2")

    def run(script: str, *args: str, env: dict | None = None) -> dict:
        res = subprocess.run([str(PY42), "-c", script, str(ROOT), *args], capture_output=True,
                             text=True, timeout=300, cwd=ROOT, env=env)
        lines = [line for line in res.stdout.splitlines() if line.startswith("RESULT ")]
        assert res.returncode == 0 and lines, res.stdout[-3000:] + res.stderr[-3000:]
        return json.loads(lines[-1][len("RESULT "):])

    return run


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "SPEC.md").exists():
        pytest.skip(f"official reference not found at {SHARED}")
    return SHARED


def _fixture_module(shared: Path):
    spec = importlib.util.spec_from_file_location("unik3d_fixture_weights", shared / "fixture_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def fixture_checkpoint(shared_dir, tmp_path_factory):
    """Factory: path of the deterministic fixture weights (SPEC) for 'vits'|'vitb'|'vitl', cached."""
    made: dict[str, Path] = {}

    def make(arch: str = "vits") -> Path:
        if arch not in made:
            from safetensors.torch import save_file
            tensors = _fixture_module(shared_dir).make(str(shared_dir / f"keys_{arch}.json"))
            path = tmp_path_factory.mktemp(f"fixture_{arch}") / "model.safetensors"
            save_file(tensors, str(path))
            made[arch] = path
        return made[arch]

    return make


@pytest.fixture
def bpy_fresh():
    """A fresh, empty Blender file for each test (Molecular Nodes style)."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy
