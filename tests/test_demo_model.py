"""The bundled demo model (model/weights_demo): it loads as the default with strict validation,
says it is a demo, recognises the repository's panorama as 360° on its own, and reconstructs the
repository's room photo along that photo's known camera.

The bands come from the demo model's measured held-out evaluation (model card,
model/weights_demo/README.md): on the 40 held-out panoramas (seed 99) it predicted 329.8-354.9
deg (true 360), so a broken export, wrong dtype or shuffled tensors, or a head that settles on
one FoV for every image (the earlier demos), fails here. The panorama sample itself measured
353.2 deg. The room photo is unlike the training rooms and the demo misreads its camera (model
card), so it is tested with its known camera, as scripts/demo.sh runs it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "model" / "weights_demo"
SAMPLE = ROOT / "samples" / "room.jpg"
SAMPLE_CAMERA = ROOT / "samples" / "room_camera.json"

PANO = ROOT / "samples" / "street_pano.jpg"

# Lowest hFoV the demo predicted on the 40 held-out panoramas (seed 99), deg, from
# model/weights_demo/README.md, less 10 %.
MEASURED_PANO_HFOV_MIN_DEG = 329.8
PANO_HFOV_MIN_DEG = MEASURED_PANO_HFOV_MIN_DEG / 1.1

pytestmark = pytest.mark.skipif(not (DEMO / "model.safetensors").is_file(),
                                reason="no bundled demo model in model/weights_demo")


@pytest.fixture(scope="module")
def predictor():
    import model
    return model.load()   # None = the bundled default


def _central_hfov_deg(rays: np.ndarray) -> float:
    from training.evaluate import central_hfov_deg
    return central_hfov_deg(rays, np.isfinite(rays).all(-1))


def test_config_marks_a_small_demo_model():
    config = json.loads((DEMO / "config.json").read_text(encoding="utf-8"))
    assert config["demo"] is True
    assert (DEMO / "model.safetensors").stat().st_size <= 20 * 2 ** 20
    assert (DEMO / "README.md").is_file()


def test_default_load_is_the_demo_with_strict_validation(predictor):
    import torch
    from model.network import UniK3D
    from model.weights import load_checkpoint
    assert predictor.demo is True
    assert Path(predictor.source).resolve() == (DEMO / "model.safetensors").resolve()
    ckpt = load_checkpoint(None)   # header shapes validated against the architecture
    net = UniK3D(ckpt.arch)
    missing, unexpected = net.load_state_dict({k: v.float() for k, v in ckpt.state_dict.items()}, strict=True)
    assert not missing and not unexpected
    assert all(torch.isfinite(v.float()).all() for v in ckpt.state_dict.values() if v.is_floating_point())


def _check_outputs(out: dict) -> None:
    h, w = out["image"].shape[:2]
    for key in ("points", "rays", "depth", "distance", "confidence"):
        assert out[key].shape[:2] == (h, w), key
        assert np.isfinite(out[key]).all(), key
    norms = np.linalg.norm(out["rays"], axis=-1)
    assert np.abs(norms - 1).max() < 1e-3


def test_panorama_sample_is_recognised_as_360(predictor):
    out = predictor.predict(str(PANO))
    _check_outputs(out)
    hfov = _central_hfov_deg(out["rays"])
    assert hfov >= PANO_HFOV_MIN_DEG, f"predicted hFoV {hfov:.1f} deg, below {PANO_HFOV_MIN_DEG:.1f}"
    # Rays all around: about half look backwards (z < 0), as in any full panorama; and
    # outdoor distances, not a room's (the GT median is 5.9 m, the buildings 10-400 m away).
    assert (out["rays"][..., 2] < 0).mean() > 0.4
    assert 2.0 < float(np.median(out["distance"])) < 60.0


def test_room_sample_with_its_known_camera(predictor):
    """As scripts/demo.sh runs it: the photo's camera given, the demo predicts distances along
    exactly those rays, at the scale of a room."""
    gt = json.loads(SAMPLE_CAMERA.read_text(encoding="utf-8"))
    out = predictor.predict(str(SAMPLE), camera=gt)
    _check_outputs(out)
    h, w = out["image"].shape[:2]
    fx, fy, cx, cy = gt["params"]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    want = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    want /= np.linalg.norm(want, axis=-1, keepdims=True)
    # The camera's rays, up to the upsampling from the network's resolution at the borders.
    err = np.degrees(np.arccos(np.clip((out["rays"] * want).sum(-1), -1, 1)))
    assert err.mean() < 0.02 and err.max() < 0.5
    assert 0.3 < float(np.median(out["distance"])) < 20.0


@pytest.mark.parametrize("cli", ["model", "unik3d_blender"])
def test_clis_say_when_the_demo_model_was_used(cli, tmp_path):
    """Without --weights both CLIs run the demo model and tell the user so on stderr."""
    import subprocess
    import sys
    if cli == "model":
        args = ["--image", str(SAMPLE), "--resolution-level", "0", "--out", str(tmp_path / "o.npz")]
    else:
        pytest.importorskip("bpy")
        args = [str(SAMPLE), "--resolution-level", "0", "--outputs", "camera", "-q",
                "-o", str(tmp_path / "o.blend")]
    res = subprocess.run([sys.executable, "-m", cli, *args], cwd=ROOT, capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "DEMO model" in res.stderr and "official UniK3D checkpoint" in res.stderr
