"""The fixture checkpoints (deterministic, well-formed, untrained weights) for the benchmarks.

Written in a separate process by `tests/fixture_weights.py`, so that its memory and time never
count in a benchmark's figures.
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
GENERATOR = ROOT / "tests" / "fixture_weights.py"


def fixture_weights(path: Path, arch: str = "vits") -> Path:
    """Write the fixture checkpoint of `arch` (vits, vitb or vitl) to `path` (kept when it is
    already there)."""
    path = Path(path)
    if not path.exists():
        subprocess.run([sys.executable, str(GENERATOR), arch, str(path)], check=True, cwd=ROOT)
    return path
