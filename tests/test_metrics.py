"""Paper metrics on constructed cases whose answers are computed by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from training import metrics as M
from model.errors import UniK3DError


def rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def tilt(rays: np.ndarray, deg: float) -> np.ndarray:
    """Turn every ray by exactly `deg` towards a direction perpendicular to it."""
    other = np.where(np.abs(rays[..., 1:2]) < 0.9, [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    t = np.cross(rays, other)
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    a = math.radians(deg)
    return rays * math.cos(a) + t * math.sin(a)


def sphere_rays(h: int = 30, w: int = 60) -> np.ndarray:
    lon = (np.arange(w) + 0.5) / w * 2 * np.pi - np.pi
    lat = (np.arange(h) + 0.5) / h * np.pi - np.pi / 2
    lon, lat = np.meshgrid(lon, lat)
    return np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)


def lattice(h: int = 12, w: int = 16, spacing: float = 10.0) -> np.ndarray:
    """A sparse (H,W,3) cloud: each point's nearest neighbour is `spacing` away."""
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.stack([j * spacing, i * spacing, np.full(i.shape, 50.0)], -1).astype(np.float64)


# ---------------------------------------------------------------- δ1, δ1^SSI, A.Rel, RMSE
def test_delta1_half_pixels_off_by_factor_two():
    gt = np.linspace(1, 5, 200)
    pred = gt.copy()
    pred[::2] *= 2.0
    assert M.delta1(pred, gt) == pytest.approx(50.0)
    pred[1::2] *= 1.2  # within 1.25: still a hit
    assert M.delta1(pred, gt) == pytest.approx(50.0)


def test_delta1_ssi_removes_scale_and_shift():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 10, size=(40, 50))
    pred = (gt - 0.5) / 2.5
    assert M.delta1(pred, gt) < 5
    assert M.delta1_ssi(pred, gt, np.ones_like(gt, bool)) == pytest.approx(100.0)


def test_delta1_ssi_outliers_excluded_from_fit_by_hand():
    # 4% of the pixels off by a factor 3: their unaligned errors are the top 4% (< 5%), so the
    # fit uses only exact pixels -> scale 1, shift 0 -> those 4% fail, δ1 = 96.
    gt = np.linspace(1, 2, 1000)
    pred = gt.copy()
    pred[-40:] *= 3.0
    assert M.delta1_ssi(pred, gt) == pytest.approx(96.0)
    # A perfect prediction scores 100 (the official strict '<' would leave nothing to fit).
    assert M.delta1_ssi(gt, gt) == pytest.approx(100.0)


def test_delta1_ssi_ignores_masked_pixels_and_negative_aligned_fails():
    gt = np.linspace(1, 2, 100)
    pred = gt * 2 + 1
    mask = np.ones(100, bool)
    pred[:10] = -1000.0
    mask[:10] = False
    assert M.delta1_ssi(pred, gt, mask) == pytest.approx(100.0)
    assert M.delta1(-gt, gt) == 0.0


def test_abs_rel_and_rmse_by_hand():
    gt = np.array([[1.0, 2.0], [4.0, 8.0]])
    pred = np.array([[1.1, 1.8], [4.0, 10.0]])
    assert M.abs_rel(pred, gt) == pytest.approx((0.1 + 0.1 + 0.0 + 0.25) / 4)
    assert M.rmse(pred, gt) == pytest.approx(math.sqrt((0.01 + 0.04 + 0 + 4) / 4))
    mask = np.array([[True, True], [True, False]])
    assert M.abs_rel(pred, gt, mask) == pytest.approx(0.2 / 3)


# ---------------------------------------------------------------- F_A
def test_f_a_identical_clouds_is_100():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(120, 160, 3)) + np.array([0, 0, 5])
    mask = rng.random((120, 160)) > 0.1
    assert M.f_a(pts, pts.copy(), mask, max_depth=10.0) == pytest.approx(100.0)
    garbage = pts.copy()
    garbage[~mask] = 1e6  # masked-out pixels are not part of either cloud
    assert M.f_a(garbage, pts, mask, max_depth=10.0) == pytest.approx(100.0)


def test_f_a_constant_offset_by_hand():
    gt = lattice()
    pred = gt + np.array([0.3, 0.0, 0.0])  # every point 0.3 m from its GT point, far from others
    max_depth = 100.0  # thresholds exp(linspace(log 0.01, log 5, 100))
    # P = R = 1 where t > 0.3, else 0. First such index j: t_j = 0.01 * 500**(j/99) > 0.3.
    j = math.floor(99 * math.log(30) / math.log(500)) + 1
    expected = 100.0 * ((99 - j) + 0.5) / 99  # trapezoids, one half-step at the edge
    assert M.f_a(pred, gt, None, max_depth) == pytest.approx(expected)
    curve = M.f1_curve(pred, gt, None, max_depth)
    assert curve["thresholds"][0] == pytest.approx(0.01) and curve["thresholds"][-1] == pytest.approx(5.0)
    assert curve["f1"][j] == 1.0 and curve["f1"][j - 1] == 0.0


def test_f_a_half_points_lost():
    gt = lattice()
    pred = gt.copy()
    pred[::2] += 1000.0  # half the points far away: precision = recall = 0.5 at every threshold
    c = M.f1_curve(pred, gt, None, 100.0)
    assert np.allclose(c["precision"], 0.5) and np.allclose(c["recall"], 0.5)
    assert M.f_a(pred, gt, None, 100.0) == pytest.approx(50.0)
    nanpred = gt.copy()
    nanpred[::2] = np.nan  # non-finite predictions are misses, not errors
    assert M.f_a(nanpred, gt, None, 100.0) == pytest.approx(50.0)


def test_nearest_distances_matches_brute_force():
    rng = np.random.default_rng(2)
    q, r = rng.normal(size=(300, 3)), rng.normal(size=(200, 3))
    brute = np.sqrt(((q[:, None] - r[None]) ** 2).sum(-1)).min(1)
    assert np.allclose(M.nearest_distances(q, r), brute)


# ---------------------------------------------------------------- ρ_A
def test_angular_errors_of_a_known_rotation():
    rays = sphere_rays()
    assert np.allclose(M.angular_errors_deg(tilt(rays, 5.0), rays), 5.0, atol=1e-6)
    # A global rotation by 5° about y moves a ray by 2·asin(sin 2.5°·sqrt(1 - y²))
    err = M.angular_errors_deg(rays @ rot_y(5.0).T, rays)
    expected = np.degrees(2 * np.arcsin(np.sin(np.radians(2.5)) * np.sqrt(1 - rays[..., 1] ** 2)))
    assert np.allclose(err, expected.ravel(), atol=1e-6)


def test_rho_a_identical_and_rotated_by_hand():
    rays = sphere_rays()
    assert M.rho_a(rays, rays, None, 15.0) == pytest.approx(100.0)
    rotated = tilt(rays, 5.0)
    # thresholds 0.5 + i*h, h = 14.5/99; hits (err 5° <= t) from i = 31 (4.5/h = 30.7):
    # trapezoids give 0.5 + 68 intervals of h -> area / 14.5 = 68.5 / 99
    assert M.rho_a(rotated, rays, None, 15.0) == pytest.approx(100 * 68.5 / 99)
    half = rays.copy()
    half[::2] = rotated[::2]
    assert M.rho_a(half, rays, None, 15.0) == pytest.approx(50 + 50 * 68.5 / 99)
    assert M.rho_a(tilt(rays, 40.0), rays, None, 30.0) == pytest.approx(0.0)


def test_rho_a_masks_missing_gt_rays():
    rays = sphere_rays()
    gt = rays.copy()
    gt[:5] = np.nan  # no GT there (e.g. outside the fisheye circle)
    pred = rays.copy()
    pred[:5] = -rays[:5]
    assert M.rho_a(pred, gt, None, 20.0) == pytest.approx(100.0)


# ---------------------------------------------------------------- per sample and aggregated
def make_sample(h=24, w=32, seed=0):
    rng = np.random.default_rng(seed)
    rays = sphere_rays(h, w)
    dist = rng.uniform(1.0, 8.0, size=(h, w))
    return {"rays": rays, "distance": dist, "mask": np.ones((h, w), bool)}


def test_evaluate_sample_perfect_and_scaled():
    gt = make_sample()
    pts = gt["rays"] * gt["distance"][..., None]
    row = M.evaluate_sample({"points": pts}, gt, "Pano", max_depth=10.0)
    assert row["group"] == "Pano"
    for k in ("delta1_ssi", "F_A", "rho_A"):
        assert row[k] == pytest.approx(100.0), k
    assert row["abs_rel"] == pytest.approx(0.0) and row["rmse"] == pytest.approx(0.0)

    scaled = M.evaluate_sample({"points": pts * 1.1}, gt, "Pano", max_depth=10.0)
    assert scaled["delta1_ssi"] == pytest.approx(100.0)  # scale removed by SSI
    assert scaled["rho_A"] == pytest.approx(100.0)  # directions unchanged
    assert scaled["abs_rel"] == pytest.approx(0.1)
    assert scaled["rmse"] == pytest.approx(0.1 * math.sqrt(np.mean(gt["distance"] ** 2)))
    assert scaled["F_A"] < 100.0


def test_evaluate_sample_group_sets_rho_bound_and_depth_kind():
    gt = make_sample()
    pts = gt["rays"] * gt["distance"][..., None]
    pred = {"points": tilt(gt["rays"], 5.0) * gt["distance"][..., None]}
    # Pano integrates to 30°: h = 29.5/99, hits from i = 16 (4.5/h = 15.1) -> (0.5 + 83) / 99
    assert M.evaluate_sample(pred, gt, "Pano", 10.0)["rho_A"] == pytest.approx(100 * 83.5 / 99)
    # L.FoV to 20°: h = 19.5/99, 4.5/h = 22.8 -> hits from 23 -> (0.5 + 76) / 99
    assert M.evaluate_sample(pred, gt, "L.FoV", 10.0)["rho_A"] == pytest.approx(100 * 76.5 / 99)
    # S.FoV evaluates z-depth, so only pixels in front of the camera count
    s = M.evaluate_sample({"points": pts}, gt, "S.FoV", 10.0)
    assert s["delta1_ssi"] == pytest.approx(100.0) and s["abs_rel"] == pytest.approx(0.0)


def test_evaluate_sample_respects_max_depth_and_mask():
    gt = make_sample()
    pts = gt["rays"] * gt["distance"][..., None]
    bad = pts.copy()
    far = gt["distance"] > 6.0
    bad[far] *= 3.0  # wrong only where GT is beyond max_depth: ignored
    row = M.evaluate_sample({"points": bad}, gt, "Pano", max_depth=6.0)
    assert row["abs_rel"] == pytest.approx(0.0) and row["F_A"] == pytest.approx(100.0)


def test_evaluate_sample_bad_input_errors():
    gt = make_sample()
    with pytest.raises(UniK3DError, match="group must be one of"):
        M.evaluate_sample({"points": gt["rays"]}, gt, "fisheye", 10.0)
    with pytest.raises(UniK3DError, match="no 'points'"):
        M.evaluate_sample({}, gt, "Pano", 10.0)
    with pytest.raises(UniK3DError, match=r"\(H, W, 3\)"):
        M.evaluate_sample({"points": gt["rays"][:3]}, gt, "Pano", 10.0)
    with pytest.raises(UniK3DError, match="max_depth"):
        M.f_a(gt["rays"], gt["rays"], None, max_depth=0.1)


def test_aggregate_means_per_group():
    rows = [
        {"group": "S.FoV", "delta1_ssi": 90.0, "F_A": 50.0, "rho_A": 80.0, "abs_rel": 0.1, "rmse": 1.0},
        {"group": "S.FoV", "delta1_ssi": 70.0, "F_A": float("nan"), "rho_A": 60.0, "abs_rel": 0.3, "rmse": 3.0},
        {"group": "Pano", "delta1_ssi": 40.0, "F_A": 20.0, "rho_A": 10.0, "abs_rel": 0.5, "rmse": 5.0},
    ]
    agg = M.aggregate(rows)
    assert list(agg) == ["S.FoV", "Pano", "All"]
    assert agg["S.FoV"]["delta1_ssi"] == pytest.approx(80.0)
    assert agg["S.FoV"]["F_A"] == pytest.approx(50.0)  # NaN left out
    assert agg["S.FoV"]["n"] == 2
    assert agg["Pano"]["rmse"] == pytest.approx(5.0)
    assert agg["All"]["delta1_ssi"] == pytest.approx(200.0 / 3)
    with pytest.raises(UniK3DError, match="group"):
        M.aggregate([{"F_A": 1.0}])
