"""A headless run leaves exactly what it was asked to write: a photo run its .blend and the raw
prediction it was asked to keep, a 4-frame video run its .blend and the shot's cache, and neither
leaves anything in the temporary folder (no Blender backup of a temporary .blend, no worker
files)."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("bpy")
pytest.importorskip("torch")

from tests.cli_run import run_cli  # noqa: E402



def run(args: list, tmp: Path) -> subprocess.CompletedProcess:
    proc = run_cli(args, tmp)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def test_a_photo_run_leaves_only_its_outputs(tmp_path, fixture_checkpoint):
    from PIL import Image
    photo = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(2).integers(0, 256, (48, 64, 3), dtype=np.uint8)).save(photo)
    out = tmp_path / "out"
    out.mkdir()
    run([photo, "-o", out / "r.blend", "--prediction", out / "r.npz", "--weights",
         fixture_checkpoint("vits"), "--resolution-level", "0"], tmp_path / "tmp")
    assert tree(out) == ["r.blend", "r.npz"]
    with np.load(out / "r.npz") as kept:   # the full-size prediction, as asked
        assert kept["points"].shape == (48, 64, 3) and kept["rays"].shape == (48, 64, 3)
    assert tree(tmp_path / "tmp") == []


def test_a_video_run_leaves_only_its_blend_and_its_cache(tmp_path, fixture_checkpoint):
    from synth.tracked_shot import make_clip
    clip = make_clip(tmp_path / "plate.mkv", n=6)
    out = tmp_path / "out"
    out.mkdir()
    run([clip, "--frames", "1-4", "-o", out / "shot.blend", "--weights", fixture_checkpoint("vits"),
         "--resolution-level", "0"], tmp_path / "tmp")
    tag = "plate_unik3d/frames_000001-000004"
    cache_files = {f"{tag}.pc2", f"{tag}.json", f"{tag}.frames.jsonl", f"{tag}.attrs"}
    names = set(tree(out)) - {"shot.blend", "plate_unik3d"}
    assert (out / "shot.blend").is_file() and cache_files <= names, names
    # Beyond those, only the cache's work folders (whose per-frame files it reuses on resume).
    assert all(n.startswith("plate_unik3d/work_") for n in names - cache_files), names
    assert tree(tmp_path / "tmp") == []
