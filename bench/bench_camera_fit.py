"""Real lenses → best Blender camera: fit error (as rendered by Cycles) and fit time, printed.

Ray fields of the official camera models (`model.cameras`) with realistic parameters at
1000×1000 (the panorama at 1000×444), fitted by `fit_camera(kind="AUTO")`; the fitted camera is
then rendered with Cycles (view direction per pixel, tiny box filter, EXR) and compared with the
target rays. Goals: OpenCV 0.10°, Fisheye624 0.15°, MEI 0.30°, panorama 0.10° (mean).
With --osl the exact OSL rig is rendered too (Blender ≥ 4.5).

Run: python bench/bench_camera_fit.py [--size 1000] [--render-size N] [--osl] [--no-render]
(--render-size renders and fits at N instead of --size, e.g. to keep the renders quick.)
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402  (bench only: the add-on never imports torch)

from model.cameras import MEI, OPENCV, Fisheye624, Spherical  # noqa: E402
from unik3d_blender.lens.camera_fit import angles_deg, fit_camera  # noqa: E402


def _rays(cam, height: int, width: int, max_theta_deg: float | None = None) -> np.ndarray:
    with torch.no_grad():
        rays = cam.get_rays(height, width).permute(1, 2, 0).double().numpy().copy()
    norm = np.linalg.norm(rays, axis=-1)
    bad = ~np.isfinite(norm) | (norm < 0.5)
    if max_theta_deg is not None:
        bad |= np.degrees(np.arccos(np.clip(rays[..., 2], -1, 1))) > max_theta_deg
    rays[bad] = np.nan
    return rays


def lenses(size: int) -> dict[str, tuple[np.ndarray, float]]:
    """name → (ray field, goal in degrees)."""
    s = size / 1000.0
    c = size / 2.0
    out = {}
    # A 64° wide lens with mild barrel distortion and a little decentring.
    opencv = OPENCV([800 * s, 800 * s, c + 7 * s, c - 5 * s, -0.08, 0.02, -0.004, 0, 0, 0,
                     2e-4, -1.5e-4, 0, 0, 0, 0])
    out["OPENCV (64°, k1=-0.08)"] = (_rays(opencv, size, size), 0.10)
    # A full-frame fisheye reaching ~85° off-axis in the corners, Aria-like mild distortion.
    fish = Fisheye624([470 * s, 470 * s, c + 3 * s, c - 2 * s, 0.03, -0.008, 0.002, -2e-4, 0, 0,
                       1e-4, -1e-4, 0, 0, 0, 0])
    out["Fisheye624 (~85° off-axis)"] = (_rays(fish, size, size, max_theta_deg=89.5), 0.15)
    # An omnidirectional MEI camera whose image circle reaches ~90° (≈180° FoV).
    mei = MEI([540 * s, 540 * s, c + 4 * s, c - 3 * s, -0.05, 0.01, 1e-4, -1e-4, 1.1])
    out["MEI (ξ=1.1, ~180°)"] = (_rays(mei, size, size, max_theta_deg=90.0), 0.30)
    pw, ph = size, int(round(size * 160 / 360))
    pano = Spherical([1, 1, 1, 1, pw, ph, math.pi, math.radians(80)])
    out["Spherical (360°×160°)"] = (_rays(pano, ph, pw), 0.10)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=1000)
    ap.add_argument("--render-size", type=int, default=None)
    ap.add_argument("--osl", action="store_true", help="also render the exact OSL rig")
    ap.add_argument("--no-render", action="store_true")
    args = ap.parse_args()

    # Fit timing at the full size.
    print(f"fit_camera(AUTO) on {args.size}×{args.size} fields (pano {args.size}×"
          f"{round(args.size * 160 / 360)}):")
    fields = lenses(args.size)
    for name, (rays, goal) in fields.items():
        fit_camera(rays)  # warm-up (imports, caches)
        t = time.perf_counter()
        fit = fit_camera(rays)
        dt = time.perf_counter() - t
        cands = ", ".join(f"{k} {v:.3f}" for k, v in sorted(fit.candidates.items(), key=lambda kv: kv[1]))
        flag = "ok" if fit.residual_deg <= goal else "MISSED"
        print(f"  {name:28s} → {fit.kind:24s} mean {fit.residual_deg:.4f}° (goal {goal:.2f}° {flag})"
              f"  p95 {fit.p95_deg:.3f}°  max {fit.max_deg:.3f}°  cover {fit.coverage:.4f}"
              f"  {dt * 1000:.0f} ms")
        print(f"      candidates: {cands}")
    if args.no_render:
        return

    import bpy  # noqa: F401  (Blender as a module)
    from unik3d_blender import compat
    from unik3d_blender.camera import osl_rig
    from synth.ray_render import render_rays

    size = args.render_size or args.size
    print(f"\nrendered with Cycles at {size}×{size} (1 sample, box filter 0.01 px):")
    bpy.ops.wm.read_homefile(use_empty=True)
    tmp = tempfile.mkdtemp(prefix="unik3d_bench_")
    for name, (rays, goal) in (lenses(size) if size != args.size else fields).items():
        h, w = rays.shape[:2]
        fit = fit_camera(rays)
        cam = bpy.data.cameras.new("fit")
        fit.apply(cam)
        t = time.perf_counter()
        got = render_rays(cam, w, h)
        dt = time.perf_counter() - t
        ok = np.isfinite(rays).all(-1) & np.isfinite(got).all(-1)
        err = angles_deg(got[ok], rays[ok])
        flag = "ok" if err.mean() <= goal else "MISSED"
        print(f"  {name:28s} {fit.kind:24s} rendered mean {err.mean():.4f}° (reported "
              f"{fit.residual_deg:.4f}°, goal {goal:.2f}° {flag})  max {err.max():.4f}°  "
              f"render {dt:.1f} s")
        if args.osl and compat.HAS_CUSTOM_CAMERA:
            rig = bpy.data.cameras.new("rig")
            osl_rig.build_exact_rig(rig, rays, fit, directory=tmp, pack=False)
            got = render_rays(rig, w, h)
            ok = np.isfinite(rays).all(-1) & np.isfinite(got).all(-1)
            err = angles_deg(got[ok], rays[ok])
            print(f"  {'':28s} {'exact OSL rig':24s} rendered mean {err.mean():.5f}°  max {err.max():.4f}°")


if __name__ == "__main__":
    main()
