"""Blender's tracking distortion models fitted to a ray field: the fit itself on exact rays, the
refusal of lenses no model can express, and a rendered check through Blender's own Movie
Distortion node (tests/distortion_render.py) in the current Blender and in 4.2 LTS."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _equidistant(w=240, h=180, f=150.0, cx=125.0, cy=88.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x, y = (u - cx) / f, (v - cy) / f
    th = np.hypot(x, y)
    s = np.where(th > 0, np.sin(th) / np.maximum(th, 1e-12), 1.0)
    return np.stack([x * s, y * s, np.cos(th)], -1)


def _rays_of(fit, w, h) -> np.ndarray:
    """The rays a fitted model assigns to each pixel (its radial function inverted numerically)."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dx, dy = u - fit.cx, v - fit.cy
    rd = np.hypot(dx, dy)
    ru = rd / fit.focal_px
    for _ in range(60):
        g = fit.radial(ru, w, h) - rd
        dg = (fit.radial(ru + 1e-6, w, h) - fit.radial(ru, w, h)) / 1e-6
        ru = ru - g / dg
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(rd > 0, ru / rd, 1.0 / fit.focal_px)
    rays = np.stack([dx * s, dy * s, np.ones_like(u)], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def test_every_model_fits_a_real_lens_and_the_best_is_kept():
    from unik3d_blender.lens import distortion as ld
    best, fits = ld.fit_lens(_equidistant())
    assert [f.model for f in fits] == list(ld.MODELS)
    assert best.rms_px == min(f.rms_px for f in fits)
    for fit in fits:     # a 95°-across equidistant lens: every model within a fifth of a pixel
        assert fit.rms_px < 0.2, fit.summary()
        assert abs(fit.cx - 125.0) < 0.05 and abs(fit.cy - 88.0) < 0.05


@pytest.mark.parametrize("model", ["POLYNOMIAL", "DIVISION", "NUKE", "BROWN"])
def test_a_model_recovers_its_own_lens(model):
    from unik3d_blender.lens import distortion as ld
    truth = ld.fit_model(_equidistant(), model)
    again = ld.fit_model(_rays_of(truth, 240, 180), model)
    assert again.rms_px < 0.05
    assert again.focal_px == pytest.approx(truth.focal_px, rel=1e-3)
    for key, value in truth.coeffs.items():
        assert again.coeffs[key] == pytest.approx(value, rel=0.05, abs=2e-3)


def test_a_lens_beyond_180_degrees_is_refused_by_name():
    from unik3d_blender.lens import distortion as ld
    from unik3d_blender.errors import AddonError
    wide = _equidistant(f=40.0)      # θ reaches ~110° at the corners
    with pytest.raises(AddonError, match="none of Blender's tracking distortion models"):
        ld.fit_lens(wide)


def test_movie_clip_carries_the_fit(bpy_fresh, tmp_path):
    from synth.writer import write_png
    from unik3d_blender.camera import movie_clip
    from unik3d_blender.lens.distortion import MODELS
    plate = tmp_path / "plate.png"
    write_png(plate, np.zeros((180, 240, 3), np.uint8))
    rays = _equidistant()
    clip, best, fits = movie_clip.make_movie_clip(str(plate), rays)
    cam = clip.tracking.camera
    assert cam.distortion_model == best.model == clip["unik3d_lens_model"]
    assert cam.focal_length_pixels == pytest.approx(best.focal_px, rel=1e-5)
    # Blender's tracker measures the principal point from the bottom-left corner.
    assert tuple(cam.principal_point_pixels) == pytest.approx((best.cx, 180 - best.cy), abs=1e-3)
    assert clip["unik3d_lens_rms_px"] == pytest.approx(best.rms_px)
    assert set(clip["unik3d_lens_fits"].keys()) == set(MODELS)


def _check(result: dict, exact_frame: bool) -> None:
    for model, r in result["models"].items():
        assert r["count"] >= 50, (model, r)
        if exact_frame:
            assert r["rms_px"] < 0.5, (model, r)
        else:
            # Blender 5.0's Movie Distortion node shifts its output by whole pixels (its enlarged
            # output domain is centred on the frame); the lens itself must still match.
            assert all(float(s).is_integer() for s in r["shift_px"]), (model, r)
            assert r["rms_after_shift_px"] < 0.5, (model, r)


def test_rendered_undistortion_matches_the_fitted_pinhole(bpy_fresh):
    from tests.distortion_render import run
    import bpy
    result = run(str(ROOT))
    _check(result, exact_frame=bpy.app.version < (4, 5, 0))


def test_rendered_undistortion_in_blender_42(run42):
    script = ("import sys, json; sys.path.insert(0, sys.argv[1]); from tests.distortion_render import run; "
              "print('RESULT ' + json.dumps(run(sys.argv[1])))")
    result = run42(script)
    assert result["version"].startswith("4.2")
    _check(result, exact_frame=True)


def test_cli_movie_clip_line(tmp_path):
    import os
    import subprocess
    import sys
    from synth.writer import write_png
    rays = _equidistant(w=96, h=72, f=60.0, cx=48.0, cy=36.0)
    pred = tmp_path / "p.npz"
    np.savez(pred, rays=rays.astype(np.float32), distance=np.full((72, 96), 3.0, np.float32))
    image = tmp_path / "plate.png"
    write_png(image, np.full((72, 96, 3), 128, np.uint8))
    res = subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(pred),
                          "--exact-rig", "never", "--movie-clip", "-o", str(tmp_path / "o.blend")],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert res.returncode == 0, res.stderr[-2000:]
    line = next(ln for ln in res.stderr.splitlines() if "movie clip:" in ln)
    assert "RMS" in line and math.isfinite(float(line.split("RMS ")[1].split(" px")[0]))
