"""The paper's training losses with the official weights and details.

All functions take network-resolution tensors: rays (B, 3, H, W), distances and confidences
(B, 1, H, W) or (B, H, W), and a boolean validity mask broadcastable to (B, H, W). Ground truth
may hold NaN/inf where it is unknown; such pixels are left out whatever the mask says, and they
never reach an operation whose gradient could turn them into NaN.

Every per-image term is a masked mean followed by sqrt(· + 1e-4), so a perfect prediction costs
sqrt(1e-4) = 0.01 per term, not 0. Images without a single valid pixel do not count in the batch
mean (the term is 0 when no image in the batch has one).
"""
from __future__ import annotations

import math

import torch

EPS_LOG = 1e-4       # inside the logs of the distance and confidence losses
EPS_SQRT = 1e-4      # sqrt(mean + 1e-4) on every per-image term
POLAR_CLIP = 0.99999  # acos argument clip for the angular loss
AZIMUTH_X_MIN = 1e-5  # |x| floor before atan2 in the angular loss

# Loss weights of the official training configs.
WEIGHTS = {"depth": 1.0, "camera": 1.0, "confidence": 0.1}


def _hw(t: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) or (B, H, W) -> (B, H, W)."""
    return t[:, 0] if t.dim() == 4 else t


def _valid(mask: torch.Tensor | None, *finite: torch.Tensor) -> torch.Tensor:
    ok = None
    for t in finite:
        f = torch.isfinite(t)
        f = f.all(dim=1) if t.dim() == 4 and t.shape[1] > 1 else _hw(f)
        ok = f if ok is None else ok & f
    if mask is not None:
        ok = ok & _hw(mask).bool()
    return ok


def _masked_mean(value: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-image mean over valid pixels (B,), and which images have any."""
    w = valid.to(value.dtype)
    count = w.flatten(1).sum(1)
    total = (value * w).flatten(1).sum(1)
    return total / count.clamp(min=1.0), count > 0


def _batch_mean(per_image: torch.Tensor, has: torch.Tensor) -> torch.Tensor:
    w = has.to(per_image.dtype)
    return (per_image * w).sum() / w.sum().clamp(min=1.0)


def ray_angles(rays: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, H, W) rays -> polar (angle from +z) and azimuth (B, H, W), as the official loss
    measures them: acos of the clipped z, atan2(y, x) with |x| ≥ 1e-5 and x = 0 counted negative."""
    r = rays / torch.linalg.vector_norm(rays, dim=1, keepdim=True).clamp(min=1e-6)
    x, y, z = r.unbind(1)
    polar = torch.acos(z.clamp(-POLAR_CLIP, POLAR_CLIP))
    sign = torch.where(x > 0, 1.0, -1.0).to(x.dtype)
    azimuth = torch.atan2(y, x.abs().clamp(min=AZIMUTH_X_MIN) * sign)
    return polar, azimuth


def polar_weights(gt_polar: torch.Tensor, pred_polar: torch.Tensor, alpha: float = 0.7) -> torch.Tensor:
    """Asymmetric weights of the polar error: 1 within 90° of the optical axis; beyond it 2α when
    the prediction is short of the GT angle (a contracted FoV), 2(1 − α) when it overshoots."""
    beyond = gt_polar > math.pi / 2
    under = gt_polar > pred_polar
    w = torch.where(under, 2.0 * alpha, 2.0 * (1.0 - alpha))
    return torch.where(beyond, w, torch.ones_like(w)).detach()


def camera_loss(pred_rays: torch.Tensor, gt_rays: torch.Tensor, mask: torch.Tensor | None = None,
                polar_weight: float = 3.0, alpha: float = 0.7) -> torch.Tensor:
    """Asymmetric angular loss ("PolarRegression"): per image sqrt((w·|Δpolar| mean · 3 +
    |Δazimuth| mean) / 4 + 1e-4); no ±π wrap on the azimuth, as in the official code."""
    valid = _valid(mask, gt_rays)
    safe_gt = torch.where(valid.unsqueeze(1), gt_rays, torch.tensor([0.0, 0.0, 1.0], device=gt_rays.device,
                                                                     dtype=gt_rays.dtype).view(1, 3, 1, 1))
    gt_polar, gt_az = ray_angles(safe_gt.detach())
    polar, az = ray_angles(pred_rays)
    w = polar_weights(gt_polar, polar, alpha)
    polar_term, has = _masked_mean(w * (gt_polar - polar).abs(), valid)
    az_term, _ = _masked_mean((gt_az - az).abs(), valid)
    per_image = torch.sqrt((polar_weight * polar_term + az_term) / (polar_weight + 1.0) + EPS_SQRT)
    return _batch_mean(per_image, has)


def _gt_and_valid(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    pred, gt = _hw(pred), _hw(gt)
    valid = _valid(mask, gt) & (torch.nan_to_num(gt, nan=0.0, posinf=0.0) > 0)
    # Unknown GT becomes 1 m: finite logs, and masked out anyway.
    return pred, torch.where(valid, gt, torch.ones_like(gt)).detach(), valid


def log_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    return (torch.log(gt + EPS_LOG) - torch.log(pred + EPS_LOG)).abs()


def distance_loss(pred_distance: torch.Tensor, gt_distance: torch.Tensor,
                  mask: torch.Tensor | None = None, quantile: float = 0.1) -> torch.Tensor:
    """Log-distance L1 ("Scale"): per image, pixels whose error is above the (1 − quantile)
    quantile of that image's errors are dropped (the worst 10 % by default), then
    sqrt(mean + 1e-4)."""
    pred, gt, valid = _gt_and_valid(pred_distance, gt_distance, mask)
    err = log_error(pred, gt)
    if quantile > 0:
        b = err.shape[0]
        flat = torch.where(valid, err, torch.full_like(err, float("nan"))).detach().reshape(b, -1)
        thr = torch.nanquantile(flat, 1.0 - quantile, dim=1)
        # Images with no valid pixel give NaN here; they are dropped by `has` below anyway.
        thr = torch.nan_to_num(thr, nan=float("inf")).view(b, 1, 1)
        valid = valid & (err <= thr)
    per_image, has = _masked_mean(err, valid)
    return _batch_mean(torch.sqrt(per_image + EPS_SQRT), has)


def confidence_target(pred_distance: torch.Tensor, gt_distance: torch.Tensor,
                      valid: torch.Tensor) -> torch.Tensor:
    """|log(ρ·s + 1e-4) − log(ρ_gt + 1e-4)| with s = median(ρ_gt)/median(ρ) over each image's
    valid pixels: the error left after fixing the global scale. Not detached."""
    b = pred_distance.shape[0]
    nan = torch.full_like(pred_distance, float("nan"))
    med_pred = torch.nanmedian(torch.where(valid, pred_distance, nan).reshape(b, -1), dim=1).values
    med_gt = torch.nanmedian(torch.where(valid, gt_distance, nan).reshape(b, -1), dim=1).values
    scale = torch.nan_to_num(med_gt / med_pred, nan=1.0).view(b, 1, 1)
    return log_error(pred_distance * scale, gt_distance)


def confidence_loss(confidence: torch.Tensor, pred_distance: torch.Tensor, gt_distance: torch.Tensor,
                    mask: torch.Tensor | None = None) -> torch.Tensor:
    """Confidence regresses the median-scaled log-distance error: sqrt(mean |t − c| + 1e-4).
    Gradients reach the distance prediction through the target too (as in the official code)."""
    pred, gt, valid = _gt_and_valid(pred_distance, gt_distance, mask)
    target = confidence_target(pred, gt, valid)
    per_image, has = _masked_mean((target - _hw(confidence)).abs(), valid)
    return _batch_mean(torch.sqrt(per_image + EPS_SQRT), has)


def rays_hfov(rays: torch.Tensor) -> torch.Tensor:
    """Horizontal FoV (B,) of a ray map (B, 3, H, W), measured along the middle row: the azimuth
    span about the optical axis (atan2(x, z), so up to ±180°) of its known rays, extended by half
    a pixel at each end (pixel centres to image edges). NaN where the row has < 2 known rays."""
    row = rays[:, :, rays.shape[2] // 2, :]
    known = torch.isfinite(row).all(dim=1)
    az = torch.atan2(torch.nan_to_num(row[:, 0]), torch.nan_to_num(row[:, 2], nan=1.0))
    inf = torch.full_like(az, float("inf"))
    span = torch.where(known, az, -inf).amax(1) - torch.where(known, az, inf).amin(1)
    n = known.sum(1).to(az.dtype)
    out = span * n / (n - 1).clamp(min=1.0)
    return torch.where(n >= 2, out.clamp(max=2 * math.pi), torch.full_like(out, float("nan")))


FOV_LOGIT_CLIP = 1e-3   # targets within this fraction of 0 or 360° are pulled to it (finite logits)


def fov_loss(pred_hfov: torch.Tensor, gt_rays: torch.Tensor, max_target: float | None = None) -> torch.Tensor:
    """Auxiliary term (not in the paper): L1 between the angular module's horizontal FoV (B,)
    and the GT rays' one, in the logit space of hFoV / 360° where the module predicts it, so a
    panorama's 360° pulls as hard as a 60° photo's. Our addition for small from-scratch models,
    whose camera head otherwise settles on one FoV for every image. Samples whose GT FoV is
    above `max_target` (radians) are left out (see `--fov-max-deg` in training.train)."""
    target = rays_hfov(gt_rays.detach())
    has = torch.isfinite(target)
    if max_target is not None:
        has = has & (torch.nan_to_num(target, nan=0.0) <= max_target)
    t = torch.nan_to_num(target, nan=math.pi) / (2 * math.pi)
    p = pred_hfov / (2 * math.pi)
    t = t.clamp(FOV_LOGIT_CLIP, 1 - FOV_LOGIT_CLIP)
    p = p.clamp(1e-6, 1 - 1e-6)
    err = (torch.logit(p) - torch.logit(t)).abs()
    return _batch_mean(err, has)


def total_loss(out: dict[str, torch.Tensor], gt_rays: torch.Tensor, gt_distance: torch.Tensor,
               mask: torch.Tensor | None = None, weights: dict[str, float] | None = None,
               quantile: float = 0.1, polar_weight: float = 3.0, alpha: float = 0.7,
               fov_max: float | None = None, camera_max: float | None = None) -> dict[str, torch.Tensor]:
    """{"loss", "depth", "camera", "confidence"} for network outputs `out` (rays, distance,
    confidence at the network size). The camera term covers every pixel with a finite GT ray
    (sky included); the distance terms need `mask` and a finite positive GT distance. A "fov"
    weight > 0 (not an official term) adds `fov_loss` on `out["intrinsics"]`. `camera_max`
    (radians, not official): samples whose GT horizontal FoV is wider get neither camera term."""
    w = dict(WEIGHTS, **(weights or {}))
    camera_mask = None
    if camera_max is not None:
        keep = torch.nan_to_num(rays_hfov(gt_rays.detach()), nan=0.0) <= camera_max
        camera_mask = keep.view(-1, 1, 1).expand(gt_rays.shape[0], *gt_rays.shape[2:])
        fov_max = camera_max if fov_max is None else min(fov_max, camera_max)
    terms = {
        "depth": distance_loss(out["distance"], gt_distance, mask, quantile),
        "camera": camera_loss(out["rays"], gt_rays, camera_mask, polar_weight, alpha),
        "confidence": confidence_loss(out["confidence"], out["distance"], gt_distance, mask),
    }
    names = ["depth", "camera", "confidence"]
    if w.get("fov", 0.0) > 0 and "intrinsics" in out:
        terms["fov"] = fov_loss(out["intrinsics"][:, 0], gt_rays, fov_max)
        names.append("fov")
    terms["loss"] = sum(w[k] * terms[k] for k in names)
    return terms
