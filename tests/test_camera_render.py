"""Render-verified cameras: Cycles (CPU, 1 sample, tiny box filter, EXR) draws each pixel's view
direction and we compare it with what camera_rays / fit_camera claim.

The world shader's colour is the incoming direction (synth/ray_render.py), so a render *is*
the camera's ray field as Blender really uses it. Tiny resolutions keep each render well under a
second (the OSL rig: a few seconds for the shader JIT).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from unik3d_blender.lens.camera_fit import angles_deg, fit_camera
from unik3d_blender.lens.rays import camera_props, rays_from_props
from synth.ray_render import render_rays
from tests.test_camera_fit import _make_camera as _camera

W, H = 32, 24


def _mean_err(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    fa, fb = np.isfinite(a).all(-1), np.isfinite(b).all(-1)
    both = fa & fb
    return float(angles_deg(a[both], b[both]).mean()), fa, fb


SENSOR = {"sensor_width": 30.0, "sensor_height": 20.0}
CAMERAS = {
    "persp_vertical_fit": {"type": "PERSP", "sensor_fit": "VERTICAL", **SENSOR, "lens": 24.0,
                           "shift_x": 0.1, "shift_y": -0.05},
    "persp_auto_fit": {"type": "PERSP", "sensor_fit": "AUTO", **SENSOR, "lens": 18.0,
                       "shift_x": -0.07, "shift_y": 0.12},
    "equidistant": {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
                    **SENSOR, "fisheye_fov": math.radians(200), "shift_x": 0.05, "shift_y": 0.02},
    "equisolid": {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "sensor_fit": "VERTICAL",
                  **SENSOR, "fisheye_lens": 8.0, "fisheye_fov": math.radians(170),
                  "shift_x": 0.05, "shift_y": -0.04},
    "polynomial": {"type": "PANO", "panorama_type": "FISHEYE_LENS_POLYNOMIAL",
                   "sensor_fit": "HORIZONTAL", **SENSOR, "fisheye_fov": math.radians(190),
                   "fisheye_polynomial_k0": 0.0, "fisheye_polynomial_k1": -0.11,
                   "fisheye_polynomial_k2": 2e-4, "fisheye_polynomial_k3": -1e-5,
                   "fisheye_polynomial_k4": 1e-8, "shift_x": 0.03, "shift_y": -0.02},
    "equirectangular": {"type": "PANO", "panorama_type": "EQUIRECTANGULAR", "sensor_fit": "AUTO",
                        **SENSOR, "latitude_min": -1.2, "latitude_max": 1.0,
                        "longitude_min": -2.5, "longitude_max": 2.9,
                        "shift_x": 0.1, "shift_y": -0.03},
    "central_cylindrical": {"type": "PANO", "panorama_type": "CENTRAL_CYLINDRICAL",
                            "sensor_fit": "AUTO", **SENSOR,
                            "central_cylindrical_range_u_min": -2.0,
                            "central_cylindrical_range_u_max": 1.5,
                            "central_cylindrical_range_v_min": -0.8,
                            "central_cylindrical_range_v_max": 1.1,
                            "central_cylindrical_radius": 1.3, "shift_x": 0.05, "shift_y": 0.1},
}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_camera_rays_match_the_render(bpy_fresh, name):
    """camera_rays is the exact inverse of what Cycles renders, incl. shift and sensor fit."""
    from unik3d_blender import camera_rays
    width, height = (H, W) if name == "persp_auto_fit" else (W, H)  # portrait: AUTO fits height
    cam = _camera(bpy_fresh, CAMERAS[name])
    expected = camera_rays(cam, width, height)
    rendered = render_rays(cam, width, height)
    mean, fe, fr = _mean_err(rendered, expected)
    assert mean < 0.02, name
    # Pixels with and without rays (fisheye circles) agree too, bar the odd pixel on the rim.
    assert (fe == fr).mean() > 0.99, name
    assert fe.any()


def _distorted_pinhole(width: int, height: int, k: float) -> np.ndarray:
    """A lens Blender has no model for: pinhole with a radial term on the ray (≈ barrel)."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    f = 0.8 * width
    x, y = (u - 0.52 * width) / f, (v - 0.47 * height) / f
    g = 1.0 + k * (x * x + y * y)
    rays = np.stack([x * g, y * g, np.ones_like(x)], -1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def _stereographic(width: int, height: int) -> np.ndarray:
    """A 200° stereographic fisheye (r = 2f·tan(θ/2)) inside a circle: no Blender model either."""
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    f = 0.25 * height / math.tan(math.radians(50))
    dx, dy = u - width / 2, v - height / 2
    r = np.hypot(dx, dy)
    theta = 2 * np.arctan(r / (2 * f))
    s = np.where(r > 0, np.sin(theta) / np.maximum(r, 1e-12), 0.0)
    rays = np.stack([dx * s, dy * s, np.cos(theta)], -1)
    rays[theta > math.radians(100)] = np.nan
    return rays


@pytest.mark.parametrize("kind, target", [
    ("PERSP", "distorted"), ("AUTO", "distorted"), ("AUTO", "stereographic"),
    ("FISHEYE_EQUIDISTANT", "stereographic")])
def test_reported_residual_is_the_rendered_error(bpy_fresh, kind, target):
    rays = _distorted_pinhole(W, H, 0.15) if target == "distorted" else _stereographic(W, H)
    fit = fit_camera(rays, kind=kind)
    cam = bpy_fresh.data.cameras.new("fit")
    fit.apply(cam)
    rendered = render_rays(cam, W, H)
    valid = np.isfinite(rays).all(-1) & np.isfinite(rendered).all(-1)
    rendered_err = angles_deg(rendered[valid], rays[valid])
    if kind != "AUTO":  # a forced model leaves a real residual, not a trivially exact case
        assert fit.residual_deg > 0.05
    assert abs(rendered_err.mean() - fit.residual_deg) < 0.1
    assert abs(rendered_err.max() - fit.max_deg) < 0.2


def test_exact_osl_rig_reproduces_every_ray(bpy_fresh, tmp_path):
    from unik3d_blender import compat
    from unik3d_blender.camera import osl_rig
    if not compat.HAS_CUSTOM_CAMERA:
        pytest.skip("custom OSL cameras need Blender 4.5+")
    rays = _stereographic(W, H)
    # A wobble no parametric camera follows.
    rays = rays + 0.02 * np.sin(np.arange(W) * 0.9)[None, :, None]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    fit = fit_camera(rays)
    assert osl_rig.recommend_exact(fit)
    cam = bpy_fresh.data.cameras.new("rig")
    osl_rig.build_exact_rig(cam, rays, fit, directory=tmp_path)
    assert cam.type == "CUSTOM"
    assert len(list(tmp_path.glob("rig_rays_*.exr"))) == 1
    rendered = render_rays(cam, W, H)
    mean, fe, fr = _mean_err(rendered, rays)
    assert mean <= 0.05
    assert (fe == fr).all()  # pixels without a ray render nothing
    # camera_rays reads the rig back from its ray map.
    from unik3d_blender import camera_rays
    back = camera_rays(cam, W, H)
    assert _mean_err(back, rays)[0] < 1e-4
    # The parametric fallback is the fitted camera again.
    osl_rig.use_parametric(cam)
    assert cam.type == fit.params["type"]
    np.testing.assert_allclose(rays_from_props(camera_props(cam), W, H), fit.rays(), atol=1e-6)


_RENDER42 = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import bpy
from unik3d_blender.camera.rays import fit_camera
from unik3d_blender.lens.camera_fit import angles_deg
from unik3d_blender.lens.rays import rays_from_props
from synth.ray_render import render_rays
cases = json.loads(sys.argv[2])
out = {"version": list(bpy.app.version)}
for name, props in cases.items():
    bpy.ops.wm.read_homefile(use_empty=True)
    target = rays_from_props(props, 32, 24)
    fit = fit_camera(target)
    cam = bpy.data.cameras.new(name)
    fit.apply(cam)
    got = render_rays(cam, 32, 24)
    ok = np.isfinite(got).all(-1) & np.isfinite(target).all(-1)
    out[name] = [fit.kind, fit.residual_deg, float(angles_deg(got[ok], target[ok]).mean()),
                 float((np.isfinite(got).all(-1) == np.isfinite(target).all(-1)).mean())]
print("RESULT " + json.dumps(out))
'''


def test_blender42_renders_the_same_cameras(run42):
    """The parametric fallback is what Blender 4.2 LTS renders too (bpy 4.2 in .venv42)."""
    import json
    names = ("persp_vertical_fit", "equidistant", "polynomial", "equirectangular")
    cases = {n: CAMERAS[n] for n in names}
    out = run42(_RENDER42, json.dumps(cases))
    assert out["version"][:2] == [4, 2]
    for name in names:
        kind, reported, rendered, agree = out[name]
        assert reported < 0.01 and rendered < 0.02, (name, out[name])
        assert agree > 0.99, (name, out[name])


def test_packed_ray_map_is_restored_when_its_file_is_gone(bpy_fresh, tmp_path):
    from unik3d_blender import compat
    from unik3d_blender.camera import osl_rig
    if not compat.HAS_CUSTOM_CAMERA:
        pytest.skip("custom OSL cameras need Blender 4.5+")
    rays = _stereographic(16, 12)
    cam = bpy_fresh.data.cameras.new("rig")
    osl_rig.build_exact_rig(cam, rays, fit_camera(rays), directory=tmp_path / "a", pack=True)
    first = cam.cycles_custom["ray_map"]
    for path in (tmp_path / "a").glob("rig_rays_*.exr"):
        path.unlink()
    (tmp_path / "b").mkdir()
    bpy_fresh.ops.wm.save_as_mainfile(filepath=str(tmp_path / "b" / "scene.blend"))
    assert osl_rig.refresh_rigs() == 1
    restored = cam.cycles_custom["ray_map"]
    assert restored != first and restored.startswith(str(tmp_path / "b"))
    from unik3d_blender import camera_rays
    assert _mean_err(camera_rays(cam, 16, 12), rays)[0] < 1e-4


def test_setup_camera_adds_the_rig_only_when_worth_it(bpy_fresh, tmp_path):
    from unik3d_blender import compat
    from unik3d_blender.camera import osl_rig
    exact_pinhole = rays_from_props(CAMERAS["persp_auto_fit"], 20, 16)
    cam = bpy_fresh.data.cameras.new("plain")
    fit, used = osl_rig.setup_camera(cam, exact_pinhole, directory=tmp_path)
    assert not used and cam.type == "PERSP" and fit.residual_deg < 1e-3
    wobbly = _stereographic(20, 16) + 0.03 * np.sin(np.arange(20) * 0.9)[None, :, None]
    cam2 = bpy_fresh.data.cameras.new("wobbly")
    if not compat.HAS_CUSTOM_CAMERA:
        fit, used = osl_rig.setup_camera(cam2, wobbly, exact="NEVER")
        assert not used
        return
    fit, used = osl_rig.setup_camera(cam2, wobbly, directory=tmp_path)
    assert used and cam2.type == "CUSTOM" and cam2["unik3d_exact_rig"]
    osl_rig.use_parametric(cam2)
    assert cam2.type == fit.params["type"] and not cam2["unik3d_exact_rig"]
    osl_rig.use_exact(cam2)
    assert cam2.type == "CUSTOM"
    from unik3d_blender.errors import AddonError
    with pytest.raises(AddonError, match="AUTO, ALWAYS, NEVER"):
        osl_rig.setup_camera(cam2, wobbly, exact="yes")
