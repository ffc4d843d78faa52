"""Camera models: round trips across the FoV, hand-computed numbers, crop/resize, JSON."""
from __future__ import annotations

import json
import math

import pytest

torch = pytest.importorskip("torch", reason="torch is not installed here (scripts/setup.sh installs it)")

from model.cameras import (EUCM, MEI, OPENCV, Fisheye624, Pinhole, Spherical, camera_from_json,  # noqa: E402
                           load_camera_json, pixel_grid)
from model.errors import UniK3DError  # noqa: E402

H, W = 120, 160


def off_axis_deg(rays: torch.Tensor) -> torch.Tensor:
    r = rays / rays.norm(dim=-1, keepdim=True)
    return torch.rad2deg(torch.arccos(r[..., 2].clamp(-1, 1)))


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a = a.double() / a.double().norm(dim=-1, keepdim=True)
    b = b.double() / b.double().norm(dim=-1, keepdim=True)
    return torch.rad2deg(torch.atan2(torch.cross(a, b, dim=-1).norm(dim=-1), (a * b).sum(-1)))


# Realistic cameras at 160x120; (camera, tolerance in px for project(unproject(uv)), min max-off-axis°)
CASES = {
    "pinhole": (Pinhole([130.0, 128.0, 81.0, 59.0]), 1e-3, 30),
    # Mild OpenCV distortion incl. tangential and thin prism. The official radial solve stops once
    # every |residual| < 1e-3 (normalised units), i.e. ~0.13 px at f=130.
    "opencv": (OPENCV([130.0, 131.0, 80.5, 60.5, -0.08, 0.015, -0.001, 0, 0, 0,
                       0.0008, -0.0005, 0.0004, 0.0, 0.0003, 0.0]), 1e-3 * 131 * 1.5, 30),
    # Aria-like fisheye reaching ~85 degrees off-axis in the corners.
    "fisheye624": (Fisheye624([66.0, 66.0, 80.0, 60.0, 0.025, -0.008, 0.001, 0, 0, 0,
                               0.0004, -0.0003, 0.0002, 0.0, 0.0001, 0.0]), 5e-2, 80),
    # xi = 1 unified model: unbounded FoV; the corners are ~138° off-axis (hFoV ~260°).
    "mei": (MEI([36.0, 36.0, 80.0, 60.0, -0.02, 0.004, 0.0003, -0.0002, 1.0]), 1e-2, 130),
    "eucm": (EUCM([60.0, 60.0, 80.0, 60.0, 0.55, 1.05]), 1e-2, 60),
}


@pytest.mark.parametrize("key", sorted(CASES))
def test_project_unproject_round_trip_across_fov(key):
    cam, tol, min_fov = CASES[key]
    uv = pixel_grid(H, W)
    rays = cam.unproject(uv)
    assert torch.isfinite(rays).all()
    assert off_axis_deg(rays).max() > min_fov  # the grid really covers the wide part of the lens
    err = (cam.project(rays) - uv).norm(dim=-1)
    assert err.max() < tol, f"{key}: max reprojection error {err.max():.4g} px"


@pytest.mark.parametrize("key", sorted(CASES))
def test_unproject_project_direction_round_trip(key):
    cam, tol, _ = CASES[key]
    torch.manual_seed(1)
    # Directions whose images lie inside the frame: take pixel rays, jitter the distance.
    uv = torch.rand(500, 2) * torch.tensor([W - 2.0, H - 2.0]) + 1.0
    dirs = cam.unproject(uv)
    pts = dirs / dirs.norm(dim=-1, keepdim=True) * (torch.rand(500, 1) * 20 + 0.5)
    back = cam.unproject(cam.project(pts))
    # tol px at the focal length ~ tol/f radians
    assert angle_deg(back, pts).max() < math.degrees(tol / float(cam.params[0])) * 2 + 1e-3


def test_spherical_round_trip_full_panorama():
    cam = Spherical.panorama(160, 80)
    uv = pixel_grid(80, 160)
    rays = cam.unproject(uv)
    assert off_axis_deg(rays).max() > 178
    # Official convention: the FoV spans (W-1) x (H-1) pixels, so the outermost pixel centres
    # overshoot: in u they wrap around (period W-1), the last row passes the pole (dropped here).
    uv, rays = uv[:-1], rays[:-1]
    uv2 = cam.project(rays)
    du = torch.remainder(uv2[..., 0] - uv[..., 0] + 79.5, 159.0) - 79.5
    assert du.abs().max() < 2e-3
    assert (uv2[..., 1] - uv[..., 1]).abs().max() < 2e-3
    pts = rays * 3.0
    assert angle_deg(cam.unproject(cam.project(pts)), pts).max() < 1e-3


def test_hand_computed_pinhole_and_spherical():
    cam = Pinhole([100.0, 200.0, 50.0, 40.0])
    assert torch.allclose(cam.project(torch.tensor([1.0, -2.0, 4.0])), torch.tensor([75.0, -60.0]))
    assert torch.allclose(cam.unproject(torch.tensor([150.0, 240.0])), torch.tensor([1.0, 1.0, 1.0]))
    sph = Spherical([1, 1, 1, 1, 101, 51, math.pi, math.pi / 2])
    # centre pixel (W-1)/2, (H-1)/2 looks down +z; v grows downwards with y = +sin(lat)
    assert torch.allclose(sph.unproject(torch.tensor([50.0, 25.0])), torch.tensor([0.0, 0.0, 1.0]), atol=1e-6)
    lon, lat = 0.5, 0.3
    d = torch.tensor([math.cos(lat) * math.sin(lon), math.sin(lat), math.cos(lat) * math.cos(lon)])
    u = lon / (2 * math.pi) * 100 + 50
    v = lat / math.pi * 50 + 25
    assert torch.allclose(sph.project(d * 7), torch.tensor([u, v]), atol=1e-4)


def test_hand_computed_opencv_uses_distorted_point_for_tangential():
    k1, k2, k3, p1, p2, s1, s2, s3, s4 = -0.1, 0.02, 0.003, 0.01, -0.02, 0.005, 0.001, -0.004, 0.002
    cam = OPENCV([100.0, 110.0, 50.0, 60.0, k1, k2, k3, 0, 0, 0, p1, p2, s1, s2, s3, s4])
    X = (0.3, -0.2, 1.0)
    x, y = X[0] / X[2], X[1] / X[2]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    xr, yr = x * rad, y * rad
    rd2 = xr * xr + yr * yr  # radius of the *distorted* point (official, not textbook)
    xd = xr + (2 * xr * xr + rd2) * p1 + 2 * xr * yr * p2 + s1 * rd2 + s2 * rd2 ** 2
    yd = yr + (2 * yr * yr + rd2) * p2 + 2 * xr * yr * p1 + s3 * rd2 + s4 * rd2 ** 2
    expected = torch.tensor([100 * xd + 50, 110 * yd + 60])
    got = cam.project(torch.tensor(X))
    assert torch.allclose(got, expected, atol=1e-4)
    # The textbook model (tangential on the undistorted point) differs measurably here.
    xt = xr + (2 * x * x + r2) * p1 + 2 * x * y * p2 + s1 * r2 + s2 * r2 ** 2
    assert abs(100 * xt + 50 - float(got[0])) > 1e-3


def test_hand_computed_fisheye624_and_mei_and_eucm():
    k = [0.03, -0.01, 0.002, 0.0005, -0.0001, 0.00002]
    cam = Fisheye624([300.0, 310.0, 320.0, 240.0, *k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    X = (0.5, 0.4, 0.7)
    a = math.hypot(X[0] / X[2], X[1] / X[2])
    th = math.atan(a)
    thd = th + sum(ki * th ** (2 * i + 3) for i, ki in enumerate(k))
    exp = (300 * thd * (X[0] / X[2]) / a + 320, 310 * thd * (X[1] / X[2]) / a + 240)
    assert torch.allclose(cam.project(torch.tensor(X)), torch.tensor(exp), atol=1e-3)

    mei = MEI([200.0, 200.0, 100.0, 80.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    # xi = 1 and no distortion: stereographic-like, m = (x, y) / (z + |X|)
    X = torch.tensor([1.0, -2.0, -0.5])  # behind the camera (FoV > 180°)
    n = float(X.norm())
    m = (1.0 / (-0.5 + n), -2.0 / (-0.5 + n))
    assert torch.allclose(mei.project(X), torch.tensor([200 * m[0] + 100, 200 * m[1] + 80]), atol=1e-4)
    assert angle_deg(mei.unproject(mei.project(X)), X) < 1e-3

    eucm = EUCM([100.0, 100.0, 50.0, 50.0, 0.5, 1.0])
    X = (1.0, 2.0, 2.0)
    d = math.sqrt(1 * (1 + 4) + 4)
    den = 0.5 * d + 0.5 * 2
    assert torch.allclose(eucm.project(torch.tensor(X)), torch.tensor([100 / den + 50, 200 / den + 50]))


def test_mei_outside_fov_gives_zero_rays_not_nan():
    cam = MEI([40.0, 40.0, 80.0, 60.0, 0.0, 0.0, 0.0, 0.0, 1.6])
    rays = cam.unproject(pixel_grid(H, W))
    assert torch.isfinite(rays).all()
    zero = rays.abs().sum(-1) == 0
    assert 0 < zero.float().mean() < 1  # corners beyond the xi>1 limit become exact zeros
    assert not zero[60, 80]


def test_get_rays_grid_and_normalisation():
    cam = Pinhole([100.0, 100.0, 80.0, 60.0])
    rays = cam.get_rays(H, W)
    assert rays.shape == (3, H, W) and rays.dtype == torch.float32
    assert torch.allclose(rays.norm(dim=0), torch.ones(H, W), atol=1e-6)
    # pixel (row 0, col 0) is the centre (0.5, 0.5)
    d = torch.tensor([(0.5 - 80) / 100, (0.5 - 60) / 100, 1.0])
    assert torch.allclose(rays[:, 0, 0], d / d.norm(), atol=1e-6)
    # MEI rays of zero length stay zero (norm clamped at 1e-4, no NaN)
    r = MEI([40.0, 40.0, 80.0, 60.0, 0.0, 0.0, 0.0, 0.0, 1.6]).get_rays(H, W)
    assert torch.isfinite(r).all()


def test_crop_resize_semantics_and_no_mutation():
    cam = Pinhole([500.0, 500.0, 320.0, 240.0])
    before = cam.params.clone()
    padded = cam.crop(-10, -20, -10, -20)  # the predictor's padding step
    assert padded.params.tolist() == [500.0, 500.0, 330.0, 260.0]
    scaled = padded.resize(0.5)
    assert scaled.params.tolist() == [250.0, 250.0, 165.0, 130.0]
    assert torch.equal(cam.params, before) and torch.equal(padded.params, torch.tensor([500.0, 500.0, 330.0, 260.0]))
    # Distortion coefficients are untouched by resize (only params[:4] scale).
    oc = OPENCV([100.0, 100, 50, 40, -0.1, 0.01, 0, 0, 0, 0, 0.001, 0, 0, 0, 0, 0]).resize(2.0)
    assert oc.params[:6].tolist() == pytest.approx([200, 200, 100, 80, -0.1, 0.01])
    assert isinstance(oc, OPENCV)


def test_spherical_crop_scales_fovs_and_size():
    cam = Spherical([1.0, 1.0, 1.0, 1.0, 100.0, 50.0, 1.5, 0.75])
    out = cam.crop(-10, -5, -10, -5)  # pad 10 px left/right, 5 px top/bottom
    # ratio W: (100 + 20) / 100 = 1.2, ratio H: (50 + 10) / 50 = 1.2
    assert out.params.tolist() == pytest.approx([1, 1, 11, 6, 120, 60, 1.8, 0.9])
    cut = cam.crop(25, 0, 25, 10)  # crop: W 100 -> 50, H 50 -> 40
    assert cut.params.tolist() == pytest.approx([1, 1, -24, 1, 50, 40, 0.75, 0.6])
    res = out.resize(0.5)  # Spherical scales params[:6] (W, H too), not the FoVs
    assert res.params.tolist() == pytest.approx([0.5, 0.5, 5.5, 3, 60, 30, 1.8, 0.9])
    assert cam.params.tolist() == pytest.approx([1, 1, 1, 1, 100, 50, 1.5, 0.75])
    # Where the old left edge (lon = (0 - 49.5) / 99 * 3 = -1.5) lands after padding, by hand:
    # (u - 59.5) / 119 * 3.6 = -1.5  ->  u = 59.5 - 1.5 * 119 / 3.6, close to the 10 px padding
    # (the official rule scales FoV by W ratios while unproject divides by W - 1).
    u_new = 59.5 - 1.5 * 119 / 3.6
    assert abs(u_new - 10) < 0.1
    old = cam.unproject(torch.tensor([0.0, 24.5]))
    new = out.unproject(torch.tensor([u_new, 29.5]))
    assert angle_deg(old, new) < 1e-3


def test_fov_properties():
    assert Pinhole([100.0, 100.0, 100.0, 50.0]).hfov == pytest.approx(math.pi / 2, abs=1e-6)
    assert Pinhole([100.0, 100.0, 100.0, 50.0]).vfov == pytest.approx(2 * math.atan(0.5), abs=1e-6)
    sph = Spherical.panorama(200, 100)
    assert sph.hfov == pytest.approx(2 * math.pi) and sph.vfov == pytest.approx(math.pi)
    assert sph.is_spherical and not sph.is_perspective
    assert Pinhole([1.0, 1, 1, 1]).is_perspective
    assert CASES["mei"][0].hfov > math.radians(250)  # beyond 180 degrees
    assert CASES["fisheye624"][0].is_fisheye


@pytest.mark.parametrize("key", sorted(CASES))
def test_json_round_trip(key, tmp_path):
    cam = CASES[key][0]
    d = cam.to_json()
    assert d["name"] == type(cam).__name__
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(d))
    back = load_camera_json(path)
    assert type(back) is type(cam) and torch.equal(back.params, cam.params)


def test_opencv_15_param_single_focal_variant():
    p15 = [120.0, 80.0, 60.0, -0.05, 0.01, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, 0.0, 0.0]
    cam = camera_from_json({"name": "OPENCV", "params": p15})
    assert cam.params.tolist() == pytest.approx([120, 120, 80, 60, -0.05, 0.01, 0, 0, 0, 0, 0.001, 0, 0, 0, 0, 0])
    assert camera_from_json(cam.to_json()).params.numel() == 16


@pytest.mark.parametrize("bad, words", [
    ({"name": "Kannala", "params": [1, 2, 3, 4]}, "unknown model"),
    ({"params": [1, 2, 3, 4]}, "name"),
    ({"name": "Pinhole", "params": [1, 2, 3]}, "expected 4 params"),
    ({"name": "Pinhole", "params": "500 500 320 240"}, "list of numbers"),
    ({"name": "Pinhole", "params": [500, 500, float("nan"), 240]}, "finite"),
    ({"name": "Pinhole", "params": [0, 500, 320, 240]}, "positive"),
    ({"name": "OPENCV", "params": [1] * 14}, "16 params"),
    ({"name": "OPENCV", "params": [100, 100, 50, 50, 0, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0, 0]}, "k4, k5, k6"),
    ({"name": "Spherical", "params": [1, 1, 1, 1, 100, 1, 3.14, 1.0]}, "must be > 1"),
    ({"name": "MEI", "params": [1, 1, 1, 1, 0, 0, 0, 0, True]}, "list of numbers"),
    ([1, 2, 3], "expected an object"),
])
def test_bad_camera_json_raises_one_line(bad, words):
    with pytest.raises(UniK3DError) as exc:
        camera_from_json(bad)
    msg = str(exc.value)
    assert words in msg and "\n" not in msg


def test_load_camera_json_file_errors(tmp_path):
    with pytest.raises(UniK3DError, match="not found"):
        load_camera_json(tmp_path / "missing.json")
    broken = tmp_path / "broken.json"
    broken.write_text("{\"name\": \"Pinhole\", ")
    with pytest.raises(UniK3DError, match="not valid JSON"):
        load_camera_json(broken)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"name": "Pinhole", "params": [1, 2]}))
    with pytest.raises(UniK3DError, match=r"wrong\.json: Pinhole camera: expected 4"):
        load_camera_json(wrong)


def test_official_demo_equirectangular_json_parses():
    cam = camera_from_json({"name": "Spherical", "params": [1, 1, 1, 1, 2048, 1024, math.pi, math.pi / 2]})
    rays = cam.get_rays(8, 16)
    assert rays.shape == (3, 8, 16) and torch.isfinite(rays).all()


def test_thin_prism_without_tangential_unprojects():
    # The official Jacobian starts from a matrix of ones here and diverges; ours starts from I.
    cam = OPENCV([130.0, 130.0, 80.0, 60.0, -0.05, 0.0, 0.0, 0, 0, 0, 0.0, 0.0, 0.002, 0.0, -0.001, 0.0])
    uv = pixel_grid(H, W)
    rays = cam.unproject(uv)
    assert torch.isfinite(rays).all()
    assert (cam.project(rays) - uv).norm(dim=-1).max() < 0.2


def test_fisheye624_15_param_variant_and_numeric_types():
    import numpy as np
    p15 = [66.0, 80.0, 60.0, 0.025, -0.008, 0.001, 0, 0, 0, 0.0004, -0.0003, 0.0002, 0, 0.0001, 0]
    cam = camera_from_json({"name": "Fisheye624", "params": np.array(p15, dtype=np.float32)})
    ref = CASES["fisheye624"][0]
    assert torch.allclose(cam.get_rays(H, W), ref.get_rays(H, W))
