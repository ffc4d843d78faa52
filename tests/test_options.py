"""One options dataclass and one set of checks: the same mistake gets the same line everywhere."""
from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender import ReconstructOptions  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.cli.image import main as cli_main  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402


def _pred() -> Prediction:
    h, w = 12, 16
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = np.stack([(u - w / 2) / w, (v - h / 2) / w, np.ones_like(u)], axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    return Prediction.from_rays(rays, np.full((h, w), 3.0, np.float32))


def test_defaults_and_normalised_fields():
    opts = ReconstructOptions()
    assert opts.outputs == ("mesh", "points", "camera") and opts.resolution_level == 9
    assert opts.exact_rig == "AUTO" and opts.device == "cpu" and opts.weights is None
    opts = ReconstructOptions(outputs="Mesh, rays", resolution_level="3", exact_rig="never")
    assert opts.outputs == ("mesh", "rays") and opts.resolution_level == 3
    assert ReconstructOptions.make(opts, mesh_step=4).mesh_step == 4 and opts.mesh_step is None


def test_an_unknown_option_is_named():
    with pytest.raises(AddonError, match="unknown reconstruction option 'mesh_stepp'"):
        ReconstructOptions.make(mesh_stepp=2)
    with pytest.raises(AddonError, match="unknown reconstruction option 'resolution'"):
        reconstruct.reconstruct_image("photo.jpg", resolution=3)


@pytest.mark.parametrize("field,value,message", [
    ("max_stretch", -1.0, "max stretch must be a positive number, got -1.0"),
    ("mesh_step", 0, "mesh step must be a whole number of pixels ≥ 1, got 0"),
    ("points_step", 2.5, "point step must be a whole number of pixels ≥ 1, got 2.5"),
    ("resolution_level", 11, "resolution level must be 0–9, got 11"),
])
def test_the_same_line_from_the_api_the_builder_and_the_command_line(bpy_fresh, tmp_path, capsys,
                                                                     field, value, message):
    with pytest.raises(AddonError) as api:
        ReconstructOptions.make(**{field: value})
    assert str(api.value) == message
    if field != "resolution_level":
        with pytest.raises(AddonError) as built:
            reconstruct.build_from_prediction(_pred(), "x", **{field: value})
        assert str(built.value) == message
    photo = tmp_path / "photo.png"
    photo.write_bytes(b"\x89PNG not really")
    flag = "--" + field.replace("_", "-")
    code = cli_main([str(photo), "-o", str(tmp_path / "out.blend"), flag, str(value)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and err == [f"error: {message}"]
    assert not (tmp_path / "out.blend").exists()


def test_float_images_are_refused_by_name(tmp_path):
    exr = tmp_path / "plate.exr"
    exr.write_bytes(b"v/1\x01" + b"\0" * 64)
    with pytest.raises(AddonError, match=r"plate\.exr: float EXR/HDR images are not supported"):
        reconstruct.ReconstructJob(str(exr))


def test_the_file_browser_offers_only_what_the_worker_reads():
    from unik3d_blender.ui import job as ui_job
    from unik3d_blender.validate import FLOAT_IMAGE_EXTENSIONS
    assert not set(ui_job.IMAGE_EXTENSIONS) & set(FLOAT_IMAGE_EXTENSIONS)


BLOCKED_BLENDER = r"""
import importlib.abc, sys

class NoBlender(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("bpy", "torch"):
            raise ImportError(f"{name} is blocked in this test")
        return None

sys.meta_path.insert(0, NoBlender())
from unik3d_blender.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("args,message", [
    (["photo.png", "--precision", "quick"], "precision must be exact or fast, got 'quick'"),
    (["photo.png", "--exact-rig", "sometimes"], "exact rig must be auto, always or never, got 'sometimes'"),
    (["photo.png", "--align", "wall"], "align must be auto, floor or level, got 'wall'"),
    (["plate.mp4", "--stabilise", "smooth"], "stabilise must be off, scale or scale+lens, got 'smooth'"),
    (["plate.mp4", "--step", "0"], "frame step must be a whole number of frames ≥ 1, got 0"),
    (["plate.mp4", "--outputs", "rays"], "a shot cannot make the 'rays' output (choose from mesh, points, camera)"),
])
def test_bad_options_are_refused_before_blender_is_loaded(tmp_path, args, message):
    """The options are checked where they are made, without bpy: a bad one is one line and exit
    2 even where Blender cannot be imported at all."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    (tmp_path / "photo.png").write_bytes(b"\x89PNG not really")
    (tmp_path / "plate.mp4").write_bytes(b"not really a movie")
    res = subprocess.run([sys.executable, "-c", BLOCKED_BLENDER, *args, "-o", str(tmp_path / "out.blend")],
                         cwd=tmp_path, capture_output=True, text=True, timeout=120,
                         env={**os.environ, "PYTHONPATH": str(root)})
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [f"error: {message}"]
    assert not (tmp_path / "out.blend").exists()
