"""The repository as a user gets it: a copy of what a fresh clone holds, and the extension zip
built from it with Blender's own tool (tests only)."""
from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def tracked_copy(dest: Path) -> Path:
    """Copy the tracked files (with their working-tree contents) to `dest`, so untracked junk
    can't leak in; skips when this is not a git checkout."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to know which files are tracked")
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for rel in filter(None, listed.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():  # tracked but deleted in the working tree: a clone wouldn't have it either
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    return dest


def blender_ext() -> Path:
    """Blender's extension tool (`blender_ext.py`) from the installed bpy 5.x module."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.origin:
        pytest.skip("bpy is not installed")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        pytest.skip("blender_ext.py not found next to bpy")
    return found[-1]


def run_blender_ext(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(blender_ext()), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def build_zip(work: Path) -> Path:
    """Build the extension zip from a fresh-clone copy of the repository under `work`."""
    src = tracked_copy(work / "src")
    out = work / "dist"
    out.mkdir()
    res = run_blender_ext("build", "--source-dir", str(src), "--output-dir", str(out), cwd=work)
    assert res.returncode == 0, res.stdout + res.stderr
    zips = list(out.glob("*.zip"))
    assert len(zips) == 1, res.stdout
    return zips[0]
