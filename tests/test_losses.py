"""The training losses on constructed cases with hand-computed values."""
from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch", reason="torch is not installed here (scripts/setup.sh installs it)")

from training import losses  # noqa: E402

FLOOR = math.sqrt(1e-4)   # what a perfect prediction costs per term


def ray(polar_deg: float, azimuth_deg: float = 0.0) -> torch.Tensor:
    """A unit ray at a given angle from +z, azimuth measured in the x-y plane from +x."""
    t, a = math.radians(polar_deg), math.radians(azimuth_deg)
    return torch.tensor([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


def one_pixel(r: torch.Tensor) -> torch.Tensor:
    return r.view(1, 3, 1, 1)


def random_rays(b=2, h=5, w=6, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(b, 3, h, w, generator=g)
    return r / r.norm(dim=1, keepdim=True)


@pytest.mark.parametrize("gt,pred,weight", [
    (100.0, 95.0, 1.4),    # beyond 90°, prediction short of the GT angle: weight 2α
    (100.0, 105.0, 0.6),   # beyond 90°, overshoot: weight 2(1 − α)
    (80.0, 75.0, 1.0),     # within 90°: no asymmetry either way
    (80.0, 85.0, 1.0),
    (150.0, 120.0, 1.4),
])
def test_camera_loss_single_ray_value(gt, pred, weight):
    # Same azimuth (x > 0, y = 0), so only the polar term counts: sqrt(3·w·|Δ|/4 + 1e-4).
    loss = losses.camera_loss(one_pixel(ray(pred)), one_pixel(ray(gt)))
    expected = math.sqrt(3 * weight * math.radians(abs(gt - pred)) / 4 + 1e-4)
    assert float(loss) == pytest.approx(expected, rel=1e-4)


def test_asymmetry_only_beyond_90_degrees():
    def cost(gt, pred):
        return float(losses.camera_loss(one_pixel(ray(pred)), one_pixel(ray(gt))))

    assert cost(60, 50) == pytest.approx(cost(60, 70), rel=1e-5)
    assert cost(89, 84) == pytest.approx(cost(89, 94), rel=1e-5)
    under, over = cost(120, 110), cost(120, 130)
    assert under > over
    assert (under ** 2 - 1e-4) / (over ** 2 - 1e-4) == pytest.approx(0.7 / 0.3, rel=1e-4)
    w = losses.polar_weights(torch.tensor([1.0, 2.0, 2.0]), torch.tensor([1.5, 1.9, 2.1]))
    assert w.tolist() == pytest.approx([1.0, 1.4, 0.6])


def test_camera_loss_azimuth_and_polar_mix():
    # Polar equal (45°), azimuth off by 30°: sqrt(|Δaz|/4 + 1e-4) with the polar term weight 3.
    loss = losses.camera_loss(one_pixel(ray(45, 30)), one_pixel(ray(45, 60)))
    assert float(loss) == pytest.approx(math.sqrt(math.radians(30) / 4 + 1e-4), rel=1e-4)


def test_perfect_prediction_costs_only_the_floor():
    rays = random_rays()
    dist = torch.rand(2, 1, 5, 6) * 10 + 0.5
    assert float(losses.camera_loss(rays, rays.clone())) == pytest.approx(FLOOR, abs=2e-4)
    assert float(losses.distance_loss(dist, dist.clone())) == pytest.approx(FLOOR, rel=1e-5)
    # Confidence exactly the error left after median scaling (here 0 everywhere).
    out = {"rays": rays, "distance": dist, "confidence": torch.zeros_like(dist)}
    terms = losses.total_loss(out, rays.clone(), dist.clone())
    assert float(terms["confidence"]) == pytest.approx(FLOOR, rel=1e-4)
    assert float(terms["loss"]) == pytest.approx(FLOOR * 2.1, abs=3e-4)


def test_distance_loss_trims_worst_ten_percent():
    # 20 pixels with distinct errors: the worst 2 are dropped.
    errors = torch.linspace(0.1, 2.0, 20)
    gt = torch.full((1, 1, 4, 5), 3.0)
    pred = (3.0 * torch.exp(-errors)).view(1, 1, 4, 5)
    per_pixel = (torch.log(torch.tensor(3.0 + 1e-4)) - torch.log(pred.flatten() + 1e-4)).abs()
    kept = per_pixel.sort().values[:18]
    assert float(losses.distance_loss(pred, gt)) == pytest.approx(math.sqrt(float(kept.mean()) + 1e-4), rel=1e-5)
    assert float(losses.distance_loss(pred, gt, quantile=0.0)) == pytest.approx(
        math.sqrt(float(per_pixel.mean()) + 1e-4), rel=1e-5)


def test_distance_loss_trims_per_image():
    # Image 0 perfect, image 1 with one huge outlier among 10 pixels: that one is trimmed, so the
    # batch mean is the floor.
    gt = torch.ones(2, 1, 2, 5) * 2.0
    pred = gt.clone()
    pred[1, 0, 0, 0] = 50.0
    assert float(losses.distance_loss(pred, gt)) == pytest.approx(FLOOR, rel=1e-5)


def test_confidence_target_is_median_scaled_and_not_detached():
    gt = torch.tensor([1.0, 2.0, 4.0, 8.0, 16.0]).view(1, 1, 1, 5)
    pred = (2.0 * gt).clone()
    pred[..., 4] *= math.e            # every pixel off by ×2 (a scale), the last by another ×e
    pred.requires_grad_(True)
    valid = torch.ones(1, 1, 5, dtype=torch.bool)
    target = losses.confidence_target(pred[:, 0], gt[:, 0], valid)
    # median(gt) = 4, median(pred) = 8 -> scale 0.5: errors 0, 0, 0, 0, 1 (up to the 1e-4 offsets)
    assert target.flatten().tolist() == pytest.approx([0, 0, 0, 0, 1.0], abs=1e-4)
    loss = losses.confidence_loss(torch.zeros_like(gt), pred, gt)
    assert float(loss.detach()) == pytest.approx(math.sqrt(0.2 + 1e-4), rel=1e-3)
    loss.backward()
    assert pred.grad is not None and pred.grad.abs().sum() > 0


def test_invalid_pixels_are_left_out_and_gradients_stay_finite():
    rays = random_rays(1, 4, 4)
    pred_rays = random_rays(1, 4, 4, seed=1).requires_grad_(True)
    gt_dist = torch.rand(1, 1, 4, 4) * 5 + 1
    pred_dist = (torch.rand(1, 1, 4, 4) * 5 + 1).requires_grad_(True)
    conf = torch.rand(1, 1, 4, 4).requires_grad_(True)
    holes = torch.zeros(1, 4, 4, dtype=torch.bool)
    holes[0, :2] = True                       # top half unknown
    gt_rays_nan = torch.where(holes.unsqueeze(1), torch.tensor(float("nan")), rays)
    gt_dist_nan = torch.where(holes.unsqueeze(1), torch.tensor(float("nan")), gt_dist)
    out = {"rays": pred_rays, "distance": pred_dist, "confidence": conf}
    terms = losses.total_loss(out, gt_rays_nan, gt_dist_nan)
    terms["loss"].backward()
    for t in (pred_rays, pred_dist, conf):
        assert torch.isfinite(t.grad).all()
        assert float(t.grad[..., :2, :].abs().sum()) == 0.0   # nothing flows from unknown pixels
    # The same as computing on the known half alone.
    keep = (slice(None), slice(None), slice(2, 4), slice(None))
    ref = losses.total_loss({k: v.detach()[keep] for k, v in out.items()}, rays[keep], gt_dist[keep])
    for k in ("depth", "camera", "confidence"):
        assert float(terms[k].detach()) == pytest.approx(float(ref[k]), rel=1e-5)
    # A mask works like NaN, and zero/negative distances count as unknown.
    masked = losses.distance_loss(pred_dist.detach(), torch.where(holes.unsqueeze(1), 0.0, gt_dist))
    assert float(masked) == pytest.approx(float(ref["depth"]), rel=1e-5)
    also = losses.distance_loss(pred_dist.detach(), gt_dist, mask=~holes)
    assert float(also) == pytest.approx(float(ref["depth"]), rel=1e-5)


def test_image_without_valid_pixels_does_not_count():
    gt = torch.ones(2, 1, 3, 3)
    gt[1] = float("nan")
    pred = gt.clone()
    pred[1] = 123.0
    assert float(losses.distance_loss(pred, gt)) == pytest.approx(FLOOR, rel=1e-5)
    assert float(losses.distance_loss(pred[1:], gt[1:])) == 0.0


def test_total_uses_the_official_weights():
    rays, pred_rays = random_rays(1, 3, 3), random_rays(1, 3, 3, seed=2)
    gt = torch.rand(1, 1, 3, 3) + 1
    out = {"rays": pred_rays, "distance": gt * 1.5, "confidence": torch.full_like(gt, 0.3)}
    t = losses.total_loss(out, rays, gt)
    assert float(t["loss"]) == pytest.approx(float(t["depth"] + t["camera"] + 0.1 * t["confidence"]), rel=1e-6)


def _pinhole_rays(h: int, w: int, hfov_deg: float) -> torch.Tensor:
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2)
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    r = torch.stack([(u - w / 2) / f, (v - h / 2) / f, torch.ones_like(u)])
    return (r / r.norm(dim=0, keepdim=True))[None]


def _equirect_rays(h: int, w: int) -> torch.Tensor:
    v, u = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    lon, lat = (u / w - 0.5) * 2 * math.pi, (v / h - 0.5) * math.pi
    return torch.stack([torch.cos(lat) * torch.sin(lon), torch.sin(lat), torch.cos(lat) * torch.cos(lon)])[None]


def test_rays_hfov_measures_pinholes_and_panoramas():
    # A pinhole's middle row spans its FoV minus half a pixel each side; the measure adds it back
    # linearly, which is exact for equiangular rows and close for a pinhole's.
    for fov in (40.0, 90.0, 120.0):
        got = math.degrees(float(losses.rays_hfov(_pinhole_rays(30, 40, fov))[0]))
        assert got == pytest.approx(fov, rel=0.02)
    assert math.degrees(float(losses.rays_hfov(_equirect_rays(20, 40))[0])) == pytest.approx(360.0, abs=1e-3)
    # Unknown rays at the ends of the row shorten the span; a row without two known rays has none.
    r = _equirect_rays(20, 40)
    r[..., :10] = float("nan")
    assert math.degrees(float(losses.rays_hfov(r)[0])) == pytest.approx(270.0, abs=0.5)
    r[..., 10, :39] = float("nan")
    assert math.isnan(float(losses.rays_hfov(r)[0]))


def test_fov_term_pulls_the_predicted_fov_toward_the_gt_in_logit_space():
    gt = torch.cat([_pinhole_rays(12, 16, 60.0), _pinhole_rays(12, 16, 100.0)])
    pred = torch.tensor([math.radians(60.0), math.radians(50.0)], requires_grad=True)
    loss = losses.fov_loss(pred, gt)
    logit = lambda deg: math.log(deg / (360.0 - deg))  # noqa: E731
    gt100 = math.degrees(float(losses.rays_hfov(gt)[1]))
    assert float(loss.detach()) == pytest.approx(0.5 * abs(logit(50.0) - logit(gt100)), abs=0.02)
    loss.backward()
    assert pred.grad[1] < 0                      # the 50° guess of a 100° view is pushed wider
    # Left out above the limit: only the first sample counts.
    assert float(losses.fov_loss(pred.detach(), gt, max_target=math.radians(80.0))) == pytest.approx(0.0, abs=0.02)
    # Off by default; on with a "fov" weight, when the intrinsics are there.
    out = {"rays": gt, "distance": torch.ones(2, 1, 12, 16), "confidence": torch.zeros(2, 1, 12, 16),
           "intrinsics": torch.stack([pred.detach(), pred.detach(), pred.detach(), pred.detach()], 1)}
    assert "fov" not in losses.total_loss(out, gt, torch.ones(2, 1, 12, 16))
    t = losses.total_loss(out, gt, torch.ones(2, 1, 12, 16), weights={"fov": 2.0})
    assert float(t["loss"]) == pytest.approx(float(t["depth"] + t["camera"] + 0.1 * t["confidence"]
                                                   + 2.0 * t["fov"]), rel=1e-6)


def test_camera_max_leaves_wide_samples_out_of_both_camera_terms():
    narrow, wide = _pinhole_rays(12, 24, 60.0), _equirect_rays(12, 24)
    gt = torch.cat([narrow, wide])
    pred_rays = torch.cat([narrow, narrow])          # right for the photo, wrong for the panorama
    k = torch.tensor([[math.radians(60.0)] * 4, [math.radians(60.0)] * 4])
    out = {"rays": pred_rays, "distance": torch.ones(2, 1, 12, 24), "confidence": torch.zeros(2, 1, 12, 24),
           "intrinsics": k}
    dist = torch.ones(2, 1, 12, 24)
    both = losses.total_loss(out, gt, dist, weights={"fov": 1.0})
    photo_only = losses.total_loss(out, gt, dist, weights={"fov": 1.0}, camera_max=math.radians(350.0))
    assert float(both["camera"]) > 0.5 and float(both["fov"]) > 1.0
    assert float(photo_only["camera"]) == pytest.approx(FLOOR, abs=1e-4)
    assert float(photo_only["fov"]) == pytest.approx(0.0, abs=0.02)
    assert float(photo_only["depth"]) == pytest.approx(float(both["depth"]))   # distances still count
