"""The SPEC's fixture ViT-S checkpoint (random but well-formed weights) for the benchmarks.

Generated in a separate process by `../shared/unik3d/fixture_weights.py`, so its memory and time
never count in a benchmark's figures.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("UNIK3D_SHARED", ROOT.parent / "shared" / "unik3d"))


def fixture_weights(path: Path, arch: str = "vits") -> Path | None:
    """Write the fixture checkpoint of `arch` (vits, vitb or vitl) to `path` (kept when it is
    already there); None when the generator is not available."""
    path = Path(path)
    if path.exists():
        return path
    if not (SHARED / "fixture_weights.py").is_file():
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, str(SHARED / "fixture_weights.py"), str(SHARED / f"keys_{arch}.json"),
                    str(path)], check=True)
    return path
