"""fit_camera / camera_rays: every Blender camera model round-trips through its ray field.

Ray fields come from real `bpy.types.Camera` datablocks with random valid parameters (both sensor
fits, non-zero shift, aspect ratios 1:2 … 2.5:1); the fitted camera is applied to a *new* camera
whose rays (from `camera_rays`) must match the target. Render checks live in
test_camera_render.py.
"""
from __future__ import annotations

import json
import zlib
import math

import numpy as np
import pytest

from unik3d_blender.lens.camera_fit import CameraFit, angles_deg, fit_camera, fit_pinhole
from unik3d_blender.lens.rays import camera_props, rays_from_props
from unik3d_blender.errors import AddonError

ASPECTS = (0.5, 0.8, 1.0, 1.5, 2.5, 0.6, 2.0)


def _random_props(kind: str, rng: np.random.Generator, fit: str) -> dict:
    base = {"sensor_fit": fit, "sensor_width": float(rng.uniform(20, 40)),
            "sensor_height": float(rng.uniform(15, 30)),
            "shift_x": float(rng.uniform(0.03, 0.15) * rng.choice([-1, 1])),
            "shift_y": float(rng.uniform(0.03, 0.15) * rng.choice([-1, 1]))}
    if kind == "PERSP":
        return {"type": "PERSP", **base, "lens": float(rng.uniform(12, 80))}
    pano = {"type": "PANO", "panorama_type": kind, **base}
    if kind == "FISHEYE_EQUIDISTANT":
        pano["fisheye_fov"] = float(np.radians(rng.uniform(100, 330)))
    elif kind == "FISHEYE_EQUISOLID":
        pano["fisheye_lens"] = float(rng.uniform(6, 14))
        pano["fisheye_fov"] = float(np.radians(rng.uniform(150, 300)))
    elif kind == "FISHEYE_LENS_POLYNOMIAL":
        pano["fisheye_fov"] = float(np.radians(rng.uniform(150, 300)))
        pano.update(fisheye_polynomial_k0=float(rng.uniform(-1e-4, 1e-4)),
                    fisheye_polynomial_k1=float(rng.uniform(-0.12, -0.05)),
                    fisheye_polynomial_k2=float(rng.uniform(-2e-4, 2e-4)),
                    fisheye_polynomial_k3=float(rng.uniform(-2e-6, 2e-6)),
                    fisheye_polynomial_k4=float(rng.uniform(-2e-8, 2e-8)))
    elif kind == "EQUIRECTANGULAR":
        pano.update(latitude_min=float(rng.uniform(-1.5, -0.3)), latitude_max=float(rng.uniform(0.3, 1.5)),
                    longitude_min=float(rng.uniform(-3.1, -0.5)), longitude_max=float(rng.uniform(0.5, 3.1)))
    elif kind == "CENTRAL_CYLINDRICAL":
        pano.update(central_cylindrical_range_u_min=float(rng.uniform(-3.0, -0.5)),
                    central_cylindrical_range_u_max=float(rng.uniform(0.5, 3.0)),
                    central_cylindrical_range_v_min=float(rng.uniform(-1.5, -0.2)),
                    central_cylindrical_range_v_max=float(rng.uniform(0.2, 1.5)),
                    central_cylindrical_radius=float(rng.uniform(0.5, 2.0)))
    return pano


def _make_camera(bpy, props: dict, name: str = "target"):
    cam = bpy.data.cameras.new(name)
    cam.type = props["type"]
    if props["type"] == "PANO":
        cam.panorama_type = props["panorama_type"]
    for key, value in props.items():
        if key not in ("type", "panorama_type"):
            setattr(cam, key, value)
    return cam


def _compare(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(mean angle° where both have rays, max angle°, fraction of pixels whose NaN-ness agrees)."""
    fa, fb = np.isfinite(a).all(-1), np.isfinite(b).all(-1)
    both = fa & fb
    err = angles_deg(a[both], b[both])
    return float(err.mean()), float(err.max()), float((fa == fb).mean())


KINDS = ["PERSP", "FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL",
         "EQUIRECTANGULAR", "CENTRAL_CYLINDRICAL"]


@pytest.mark.parametrize("kind", KINDS)
def test_fit_recovers_every_blender_model(bpy_fresh, kind):
    from unik3d_blender import camera_rays
    rng = np.random.default_rng(zlib.crc32(kind.encode()))
    for trial, aspect in enumerate(ASPECTS):
        height = 40
        width = int(round(height * aspect))
        # Every sensor fit is used for every model across the aspect ratios.
        fit_mode = ("HORIZONTAL", "VERTICAL", "AUTO")[trial % 3]
        for _ in range(20):  # a random fisheye circle may be tiny: draw until it fills 30 %+
            target_cam = _make_camera(bpy_fresh, _random_props(kind, rng, fit_mode))
            target = camera_rays(target_cam, width, height)
            if np.isfinite(target).all(-1).mean() > 0.3:
                break
        assert np.isfinite(target).all(-1).mean() > 0.3, "the random camera should see something"
        for fit_kind in (kind, "AUTO"):
            fit = fit_camera(target, kind=fit_kind)
            out = bpy_fresh.data.cameras.new(f"fit{trial}")
            fit.apply(out)
            got = camera_rays(out, width, height)
            mean, worst, agree = _compare(got, target)
            context = f"{kind} {width}x{height} fit as {fit_kind}->{fit.kind}: {target_cam.sensor_fit}"
            assert mean < 0.05, context
            assert fit.residual_deg < 0.05, context
            # The reported error is the error of the applied camera, not of an internal model.
            assert abs(fit.residual_deg - mean) < 1e-3, context
            # Every target ray is rendered (the fitted image circle holds the valid region).
            assert fit.coverage == 1.0, context
            assert agree > 0.97, context
        if kind in ("PERSP", "FISHEYE_EQUIDISTANT"):  # unambiguous: AUTO must pick the model
            assert fit.kind == kind


def test_auto_prefers_simpler_model_for_pinhole():
    props = {"type": "PERSP", "sensor_fit": "HORIZONTAL", "sensor_width": 36.0,
             "sensor_height": 24.0, "lens": 35.0, "shift_x": 0.05, "shift_y": -0.02}
    rays = rays_from_props(props, 60, 40)
    fit = fit_camera(rays)
    assert fit.kind == "PERSP"
    # Exact at the first kind tried, so AUTO tries no other (none could be chosen over it).
    assert list(fit.candidates) == ["PERSP"]
    # The polynomial fisheye can mimic a narrow pinhole closely, but only approximately.
    assert fit_camera(rays, "FISHEYE_LENS_POLYNOMIAL").residual_deg >= fit.residual_deg
    assert fit.params["lens"] == pytest.approx(35.0, rel=1e-5)
    assert fit.params["shift_x"] == pytest.approx(0.05, abs=1e-6)
    assert fit.params["shift_y"] == pytest.approx(-0.02, abs=1e-6)


def test_perspective_principal_point_convention():
    """cx = W/2 − shift_x·W, cy = H/2 + shift_y·W for a landscape PERSP camera."""
    w, h, f, cx, cy = 80, 50, 70.0, 35.0, 29.0
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    fit = fit_camera(rays, kind="PERSP")
    p = fit.params
    assert p["lens"] * w / p["sensor_width"] == pytest.approx(f, rel=1e-5)
    assert w / 2 - p["shift_x"] * w == pytest.approx(cx, abs=1e-4)
    assert h / 2 + p["shift_y"] * w == pytest.approx(cy, abs=1e-4)


@pytest.mark.parametrize("w,h", [(80, 50), (50, 80)])
def test_per_frame_pinhole_fit_from_points(w, h):
    """fit_pinhole (the video's per-frame lens) reads points at any distance as rays and gives
    the same principal point convention and focal length as the full PERSP fit."""
    f, cx, cy = 70.0, 0.45 * w, 0.55 * h
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    points = rays * np.random.default_rng(3).uniform(0.5, 20.0, (h, w, 1))
    points[:5, :5] = np.nan  # pixels without a prediction are ignored
    p = fit_pinhole(points)
    side = max(w, h)
    assert p["lens"] * side / 36.0 == pytest.approx(f, rel=1e-5)
    assert w / 2 - p["shift_x"] * side == pytest.approx(cx, abs=1e-3)
    assert h / 2 + p["shift_y"] * side == pytest.approx(cy, abs=1e-3)
    assert p["hfov_deg"] == pytest.approx(math.degrees(2 * math.atan(w / (2 * f))), rel=1e-5)
    assert p["residual_deg"] < 1e-3
    full = fit_camera(rays, kind="PERSP").params
    for key, value in full.items():
        assert p[key] == (value if isinstance(value, str) else pytest.approx(value, rel=1e-4, abs=1e-6))
    with pytest.raises(AddonError, match="look forward"):
        fit_pinhole(-rays)  # every ray points backwards


def test_fit_ignores_nan_and_is_deterministic():
    props = {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
             "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(200),
             "shift_x": 0.04, "shift_y": -0.03}
    rays = rays_from_props(props, 90, 60)
    holes = np.random.default_rng(0).random(rays.shape[:2]) < 0.3
    rays[holes] = np.nan
    a = fit_camera(rays)
    b = fit_camera(rays)
    assert a.kind == "FISHEYE_EQUIDISTANT"
    assert a.residual_deg < 1e-3
    assert a.params == b.params and a.residual_deg == b.residual_deg
    assert a.params["fisheye_fov"] == pytest.approx(math.radians(200), rel=1e-5)


def test_noisy_field_reports_its_noise():
    props = {"type": "PERSP", "sensor_fit": "AUTO", "sensor_width": 36.0, "sensor_height": 24.0,
             "lens": 28.0, "shift_x": 0.0, "shift_y": 0.0}
    rays = rays_from_props(props, 120, 80)
    noise = np.random.default_rng(1).normal(scale=math.radians(0.2), size=rays.shape)
    noisy = rays + noise
    noisy /= np.linalg.norm(noisy, axis=-1, keepdims=True)
    fit = fit_camera(noisy, kind="PERSP")
    truth = float(angles_deg(rays, noisy).mean())
    assert fit.residual_deg == pytest.approx(truth, rel=0.05)
    assert fit.max_deg > fit.p95_deg > fit.median_deg > 0
    assert fit.params["lens"] == pytest.approx(28.0, rel=0.01)


def test_uncovered_pixels_are_counted_not_hidden():
    """A full-frame fisheye cannot be an EQUIDISTANT camera (its circle is inscribed)."""
    props = {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "sensor_fit": "HORIZONTAL",
             "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_lens": 15.0,
             "fisheye_fov": 2 * math.pi, "shift_x": 0.0, "shift_y": 0.0}
    rays = rays_from_props(props, 60, 60)
    assert np.isfinite(rays).all()
    fit = fit_camera(rays, kind="FISHEYE_EQUIDISTANT")
    assert fit.coverage < 0.9
    auto = fit_camera(rays)
    assert auto.kind in ("FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL")
    assert auto.coverage == 1.0


def test_to_dict_is_json_and_round_trips():
    props = {"type": "PERSP", "sensor_fit": "VERTICAL", "sensor_width": 36.0,
             "sensor_height": 24.0, "lens": 50.0, "shift_x": 0.1, "shift_y": 0.0}
    fit = fit_camera(rays_from_props(props, 30, 50))
    d = json.loads(json.dumps(fit.to_dict()))
    back = CameraFit.from_dict(d)
    assert back.kind == fit.kind and back.params == fit.params
    assert back.resolution == (30, 50)
    np.testing.assert_allclose(back.rays(), fit.rays())


def test_apply_sets_camera_and_scene(bpy_fresh):
    props = {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
             "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": 3.0,
             "shift_x": 0.02, "shift_y": 0.01}
    fit = fit_camera(rays_from_props(props, 64, 48))
    cam = bpy_fresh.data.cameras.new("c")
    scene = bpy_fresh.context.scene
    fit.apply(cam, scene)
    assert cam.type == "PANO" and cam.panorama_type == "FISHEYE_EQUIDISTANT"
    assert (scene.render.resolution_x, scene.render.resolution_y) == (64, 48)
    assert cam["unik3d_fit_kind"] == "FISHEYE_EQUIDISTANT"
    assert camera_props(cam)["fisheye_fov"] == pytest.approx(3.0, rel=1e-6)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((4, 4)), "(H, W, 3)"),
    (np.full((10, 10, 3), np.nan), "valid rays"),
    (np.zeros((10, 10, 3)), "valid rays"),
])
def test_bad_input_is_one_clear_error(bad, message):
    with pytest.raises(AddonError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit_camera(bad)


def test_unknown_kind_is_rejected():
    rays = rays_from_props({"type": "PERSP", "sensor_fit": "AUTO", "sensor_width": 36.0,
                            "sensor_height": 24.0, "lens": 50.0}, 8, 8)
    with pytest.raises(AddonError, match="unknown kind 'ORTHO'"):
        fit_camera(rays, kind="ORTHO")


def test_orthographic_camera_has_no_rays(bpy_fresh):
    from unik3d_blender import camera_rays
    cam = bpy_fresh.data.cameras.new("o")
    cam.type = "ORTHO"
    with pytest.raises(AddonError, match="ORTHO"):
        camera_rays(cam, 8, 8)


# --------------------------------------------------------------------------------------------
# Official camera JSON export: the official model's rays match the Blender camera's.

EXPORT_CASES = {
    "persp": ({"type": "PERSP", "sensor_fit": "VERTICAL", "sensor_width": 36.0, "sensor_height": 24.0,
               "lens": 24.0, "shift_x": 0.1, "shift_y": -0.05}, "Pinhole", 1e-3),
    "equidistant_160": ({"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
                         "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(160),
                         "shift_x": 0.05, "shift_y": 0.02}, "Fisheye624", 1e-3),
    "equisolid_170": ({"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "sensor_fit": "AUTO",
                       "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(170),
                       "fisheye_lens": 10.0, "shift_x": 0.05, "shift_y": 0.02}, "Fisheye624", 1e-3),
    "polynomial_170": ({"type": "PANO", "panorama_type": "FISHEYE_LENS_POLYNOMIAL", "sensor_fit": "AUTO",
                        "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(170),
                        "fisheye_polynomial_k0": 0.0, "fisheye_polynomial_k1": -0.09,
                        "fisheye_polynomial_k2": 2e-4, "fisheye_polynomial_k3": -1e-5,
                        "fisheye_polynomial_k4": 1e-8, "shift_x": 0.03, "shift_y": -0.02},
                       "Fisheye624", 0.02),
    "equidistant_220": ({"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
                         "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(220),
                         "shift_x": 0.05, "shift_y": 0.02}, "MEI", 0.1),
}


@pytest.mark.parametrize("case", sorted(EXPORT_CASES))
def test_camera_json_export_matches_official_rays(case):
    pytest.importorskip("torch")
    from model.cameras import camera_from_json
    from unik3d_blender.lens.camera_json import export_camera_json
    props, name, tol = EXPORT_CASES[case]
    w, h = 80, 60
    cam, reported = export_camera_json(props, w, h)
    assert cam["name"] == name
    official = camera_from_json(json.loads(json.dumps(cam))).get_rays(h, w).permute(1, 2, 0).double().numpy()
    blender = rays_from_props(props, w, h)
    ok = np.isfinite(blender).all(-1)
    err = angles_deg(official[ok], blender[ok])
    assert err.max() < tol, case
    assert reported == pytest.approx(err.max(), abs=0.01)


def test_spherical_export_of_a_fitted_official_panorama():
    torch = pytest.importorskip("torch")  # noqa: F841
    from model.cameras import Spherical, camera_from_json
    from unik3d_blender.lens.camera_json import camera_json
    w, h = 90, 40
    target = Spherical([1, 1, 1, 1, w, h, math.pi, math.radians(80)]).get_rays(h, w)
    target = target.permute(1, 2, 0).double().numpy()
    fit = fit_camera(target)
    assert fit.kind == "EQUIRECTANGULAR" and fit.residual_deg < 1e-3
    cam = camera_json(fit)
    assert cam["name"] == "Spherical"
    np.testing.assert_allclose(cam["params"][4:], [w, h, math.pi, math.radians(80)], rtol=1e-5)
    again = camera_from_json(cam).get_rays(h, w).permute(1, 2, 0).double().numpy()
    assert angles_deg(again, target).max() < 1e-3


def _equirect_props(lon_min, lon_max, lat_min, lat_max):
    return {"type": "PANO", "panorama_type": "EQUIRECTANGULAR", "sensor_fit": "AUTO",
            "sensor_width": 36.0, "sensor_height": 24.0, "shift_x": 0.0, "shift_y": 0.0,
            "longitude_min": lon_min, "longitude_max": lon_max,
            "latitude_min": lat_min, "latitude_max": lat_max}


def test_spherical_export_of_a_blender_panorama_is_exact():
    """A centred Blender equirectangular maps to the official Spherical with W+1, H+1 and its FoV."""
    torch = pytest.importorskip("torch")  # noqa: F841
    from model.cameras import camera_from_json
    from unik3d_blender.lens.camera_json import camera_json
    w, h = 64, 24
    props = _equirect_props(-math.pi, math.pi, -math.radians(70), math.radians(70))
    cam = camera_json(props, w, h)
    np.testing.assert_allclose(cam["params"][4:], [w + 1, h + 1, math.pi, math.radians(70)], rtol=1e-6)
    official = camera_from_json(cam).get_rays(h, w).permute(1, 2, 0).double().numpy()
    assert angles_deg(official, rays_from_props(props, w, h)).max() < 1e-3


def test_spherical_export_refuses_a_mirrored_panorama():
    from unik3d_blender.lens.camera_json import camera_json
    props = _equirect_props(math.pi, -math.pi, -1.0, 1.0)
    with pytest.raises(AddonError, match="mirrored equirectangular"):
        camera_json(props, 32, 16)


def test_camera_json_refuses_models_without_official_counterpart():
    from unik3d_blender.lens.camera_json import camera_json
    props = {"type": "PANO", "panorama_type": "CENTRAL_CYLINDRICAL", "sensor_fit": "AUTO",
             "sensor_width": 36.0, "sensor_height": 24.0, "central_cylindrical_range_u_min": -1.0,
             "central_cylindrical_range_u_max": 1.0, "central_cylindrical_range_v_min": -1.0,
             "central_cylindrical_range_v_max": 1.0, "central_cylindrical_radius": 1.0}
    with pytest.raises(AddonError, match="CENTRAL_CYLINDRICAL has no official"):
        camera_json(props, 20, 10)


# --------------------------------------------------------------------------------------------
# Ray fan

def test_ray_fan_vertices_lie_on_the_rays(bpy_fresh):
    from unik3d_blender.camera.ray_fan import build_ray_fan
    props = {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "sensor_fit": "AUTO",
             "sensor_width": 36.0, "sensor_height": 24.0, "fisheye_fov": math.radians(250),
             "shift_x": 0.0, "shift_y": 0.0}
    rays = rays_from_props(props, 60, 40)
    dist = np.full((40, 60), 3.0)
    dist[:, 30:] = 5.0
    obj = build_ray_fan(rays, dist, samples=8)
    co = np.empty(len(obj.data.vertices) * 3, dtype=np.float32)
    obj.data.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    assert np.allclose(co[0], 0.0)
    tips = co[1:]
    length = np.linalg.norm(tips, axis=1)
    assert set(np.round(length, 4)) <= {3.0, 5.0}
    # Camera-local (x, −y, −z) of each tip is a ray of the field; some look backwards (> 180°).
    cv = np.stack([tips[:, 0], -tips[:, 1], -tips[:, 2]], axis=1) / length[:, None]
    flat = rays[np.isfinite(rays).all(-1)]
    nearest = np.max(flat @ cv.T, axis=0)
    assert np.all(nearest > 1 - 1e-9)
    assert (cv[:, 2] < 0).any()
    # One edge per ray from the centre, plus the grid lines between tips.
    edges = np.empty(len(obj.data.edges) * 2, dtype=np.int32)
    obj.data.edges.foreach_get("vertices", edges)
    edges = edges.reshape(-1, 2)
    assert (edges[:, 0] == 0).sum() == len(tips)
    assert len(edges) > len(tips)
    assert obj.hide_render


def test_extrapolated_rays_fill_the_fisheye_corners(bpy_fresh):
    from unik3d_blender import camera_rays
    cam = _make_camera(bpy_fresh, {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID",
                                   "sensor_fit": "AUTO", "sensor_width": 36.0, "sensor_height": 24.0,
                                   "fisheye_lens": 8.0, "fisheye_fov": math.radians(180),
                                   "shift_x": 0.0, "shift_y": 0.0})
    clipped = camera_rays(cam, 48, 32)
    full = camera_rays(cam, 48, 32, extrapolate=True)
    inside = np.isfinite(clipped).all(-1)
    assert 0.3 < inside.mean() < 0.95
    assert np.isfinite(full).all()
    np.testing.assert_allclose(full[inside], clipped[inside])
    np.testing.assert_allclose(np.linalg.norm(full, axis=-1), 1.0)


def test_write_camera_json_of_a_fit(tmp_path):
    from unik3d_blender.lens.camera_json import write_camera_json
    props = {"type": "PERSP", "sensor_fit": "AUTO", "sensor_width": 36.0, "sensor_height": 24.0,
             "lens": 50.0, "shift_x": 0.1, "shift_y": 0.0}
    fit = fit_camera(rays_from_props(props, 64, 48))
    err = write_camera_json(fit, tmp_path / "cam.json")
    cam = json.loads((tmp_path / "cam.json").read_text())
    assert err == 0.0 and cam["name"] == "Pinhole"
    # f = 50 mm · 64 px / 36 mm; cx = W/2 − shift_x·W; cy = H/2.
    np.testing.assert_allclose(cam["params"], [50 * 64 / 36, 50 * 64 / 36, 32 - 6.4, 24], rtol=1e-5)
