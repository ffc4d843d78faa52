"""The README's gallery script: run as documented (scripts/gallery.sh), at a tiny size, it makes
every image the README shows, each small and with a picture in it; the committed ones are small
too."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
GALLERY = ROOT / "docs" / "gallery"
LIMIT = 300_000


def _picture(path: Path) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB")).astype(int)


def test_the_committed_gallery_is_small_and_in_the_readme():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    names = sorted(p.name for p in GALLERY.iterdir())
    assert names == ["evaluation.png", "room.jpg", "street_pano.jpg"]
    for name in names:
        assert 0 < os.path.getsize(GALLERY / name) <= LIMIT, name
        assert f"docs/gallery/{name}" in readme, name


def test_gallery_script_regenerates_every_image(tmp_path):
    if not (ROOT / ".venv" / "bin" / "python").exists():
        pytest.skip("scripts/gallery.sh runs in .venv (scripts/setup.sh)")
    out = tmp_path / "gallery"
    proc = subprocess.run(["bash", str(ROOT / "scripts" / "gallery.sh"), "--out", str(out), "--max-size", "96",
                           "--samples", "2", "--synth-count", "3"],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in GALLERY.iterdir())
    for path in out.iterdir():
        assert 0 < os.path.getsize(path) <= LIMIT, path.name
        px = _picture(path)
        assert px.std() > 10, path.name                      # a picture, not a flat fill
    # the two reconstructions: photo panel and side panel next to each other, over captions
    for name in ("room.jpg", "street_pano.jpg"):
        px = _picture(out / name)
        half = px.shape[1] // 2
        left, right = px[: px.shape[0] * 2 // 3, :half - 4], px[: px.shape[0] * 2 // 3, half + 4:]
        assert np.abs(left - right).mean() > 10, name        # the side view is not the photo again
