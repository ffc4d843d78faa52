"""Shared pytest fixtures. The official reference data the parity tests need is in tests/data/official."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OFFICIAL = ROOT / "tests" / "data" / "official"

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
def official_dir() -> Path:
    """tests/data/official: the official checkpoints' key manifests and one reference case."""
    return OFFICIAL


@pytest.fixture(scope="session")
def fixture_checkpoint(tmp_path_factory):
    """Factory: path of the deterministic fixture weights for 'vits'|'vitb'|'vitl', cached."""
    pytest.importorskip("torch")
    pytest.importorskip("safetensors")
    from tests.fixture_weights import write_fixture
    made: dict[str, Path] = {}

    def make(arch: str = "vits") -> Path:
        if arch not in made:
            made[arch] = write_fixture(arch, tmp_path_factory.mktemp(f"fixture_{arch}") / "model.safetensors")
        return made[arch]

    return make


@pytest.fixture
def bpy_fresh():
    """A fresh, empty Blender file for each test (Molecular Nodes style)."""
    bpy = pytest.importorskip("bpy")
    bpy.ops.wm.read_homefile(use_empty=True)
    yield bpy


@pytest.fixture
def addon(bpy_fresh, monkeypatch, tmp_path):
    """The add-on enabled the way Blender enables it, with its own preferences; weights go to a
    temporary folder so nothing touches the real user folders."""
    import addon_utils
    monkeypatch.setenv("UNIK3D_WEIGHTS_DIR", str(tmp_path / "weights"))
    monkeypatch.delenv("UNIK3D_PYTHON", raising=False)
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    from unik3d_blender.ui import settings as addon_settings
    prefs = addon_settings.addon_preferences()
    assert prefs is not None, "the add-on's preferences are not registered"
    yield bpy_fresh, prefs
    addon_utils.disable("unik3d_blender", default_set=True)


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """Say how many tests skipped, also when none did (pytest's own line is silent about zero)."""
    skipped = len(terminalreporter.stats.get("skipped", []))
    terminalreporter.write_line(f"skipped: {skipped}" + (" (reasons above)" if skipped else ""))
