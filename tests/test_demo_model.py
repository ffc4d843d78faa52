"""The bundled demo model (model/weights_demo): it loads as the default with strict validation,
says it is a demo, and gives finite, unit-ray, plausible-camera predictions on the repository's
pinhole sample.

The hFoV band comes from the demo model's measured held-out evaluation (model card,
model/weights_demo/README.md): on the 40 held-out pinhole samples it predicted 49.7-109.2 deg
(true 30-120 deg, median error 32 %), widened here by 10 %. It excludes the ~150 deg the
previous demo predicted for everything, and any broken export, wrong dtype or shuffled tensors;
the sample itself (73.7 deg) measured 81.6 deg.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "model" / "weights_demo"
SAMPLE = ROOT / "samples" / "room.jpg"
SAMPLE_CAMERA = ROOT / "samples" / "room_camera.json"

# Range of the demo's predicted hFoV on the 40 held-out pinhole samples (seed 99), deg,
# from model/weights_demo/README.md, widened by 10 %.
MEASURED_PINHOLE_HFOV_DEG = (49.7, 109.2)
HFOV_BAND_DEG = (MEASURED_PINHOLE_HFOV_DEG[0] / 1.1, MEASURED_PINHOLE_HFOV_DEG[1] * 1.1)

pytestmark = pytest.mark.skipif(not (DEMO / "model.safetensors").is_file(),
                                reason="no bundled demo model in model/weights_demo")


@pytest.fixture(scope="module")
def predictor():
    import model
    return model.load()   # None = the bundled default


def _central_hfov_deg(rays: np.ndarray) -> float:
    from model.evaluate import central_hfov_deg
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


def test_pinhole_sample_prediction_is_sane(predictor):
    gt = json.loads(SAMPLE_CAMERA.read_text(encoding="utf-8"))
    fx, _, cx, _ = gt["params"]
    gt_hfov = math.degrees(2 * math.atan(cx / fx))   # cx = W/2 for this sample (73.7 deg)
    out = predictor.predict(str(SAMPLE))
    h, w = out["image"].shape[:2]
    for key in ("points", "rays", "depth", "distance", "confidence"):
        assert out[key].shape[:2] == (h, w), key
        assert np.isfinite(out[key]).all(), key
    norms = np.linalg.norm(out["rays"], axis=-1)
    assert np.abs(norms - 1).max() < 1e-3
    # Rays look forward (a pinhole photo) and distances are those of a room, not of a city.
    assert (out["rays"][..., 2] > 0).all()
    assert 0.3 < float(np.median(out["distance"])) < 20.0
    hfov = _central_hfov_deg(out["rays"])
    lo, hi = HFOV_BAND_DEG
    assert lo <= hfov <= hi, (f"predicted hFoV {hfov:.1f} deg outside the measured band [{lo:.1f}, {hi:.1f}] "
                              f"(GT {gt_hfov:.1f})")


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
