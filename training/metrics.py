"""The UniK3D paper's evaluation metrics (numpy only; torch is not needed).

Paper (Piccinelli et al., CVPR 2025, §4): δ1^SSI (δ1 after a scale-and-shift alignment), F_A (area
under the F1 curve of the 3D point clouds for thresholds up to 1/20 of the dataset's maximum depth)
and ρ_A (area under the curve of the fraction of rays within an angular error, up to 15°, 20°, 30°
for small-FoV, large-FoV and panoramic data), plus A.Rel and RMSE. Where the paper is silent we
follow the official evaluation code (`unik3d/utils/evaluation_depth.py` and the datasets'
`accumulate_metrics_3d`); every place where the paper leaves a choice open, or where we depart
from that code, is marked "CHOICE" below.

All metrics are per sample; `aggregate` averages samples per group (S.FoV, L.FoV, Pano), as the
official `get_evaluation` averages per-image values (not pixel-weighted).
"""
from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

from model.errors import UniK3DError

__all__ = [
    "GROUPS", "RHO_MAX_DEG", "delta1", "ssi_align", "delta1_ssi", "abs_rel", "rmse",
    "nearest_distances", "f1_thresholds", "f1_curve", "f_a", "angular_errors_deg", "rho_curve",
    "rho_a", "evaluate_sample", "aggregate", "METRICS",
]

GROUPS = ("S.FoV", "L.FoV", "Pano")
# Paper: ρ_A integrates the angular-error curve up to 15°, 20°, 30° for S.FoV, L.FoV, Pano.
# CHOICE: we pick the bound from the sample's group, as the paper says. The official code instead
# picks it from the GT rays' largest polar angle (<100° → 15, <190° → 20, else 30); since a polar
# angle never exceeds 180°, its panoramas get 20, not the 30 the paper states.
RHO_MAX_DEG = {"S.FoV": 15.0, "L.FoV": 20.0, "Pano": 30.0}
RHO_MIN_DEG = 0.5      # official: thresholds linspace(0.5°, max, 100)
RHO_STEPS = 100
F_MIN_THRESHOLD = 0.01  # official: the datasets' min_depth (0.01 m) is the first F1 threshold
F_STEPS = 100
MAX_POINTS_3D = 75_000  # official eval_3d resamples the maps (nearest) to at most 75k valid pixels
SSI_TRIM = 0.05         # official ssi(): fit on pixels below the 95% quantile of |gt - pred|
SSI_RIDGE = 1e-4        # official ssi(): 1e-4·I added to the 2x2 normal equations
METRICS = ("delta1_ssi", "F_A", "rho_A", "abs_rel", "rmse")


def _as(a: Any, name: str) -> np.ndarray:
    try:
        return np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise UniK3DError(f"metrics: {name} is not a numeric array") from None


def _mask(mask: Any, shape: tuple[int, ...], name: str = "mask") -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    m = np.asarray(mask).astype(bool)
    if m.shape != shape:
        raise UniK3DError(f"metrics: {name} has shape {m.shape}, expected {shape}")
    return m


def _check_same(a: np.ndarray, b: np.ndarray, what: str) -> None:
    if a.shape != b.shape:
        raise UniK3DError(f"metrics: {what} shapes differ: prediction {a.shape}, ground truth {b.shape}")


# ---------------------------------------------------------------------------------------------
# depth metrics
def _depth_pair(pred: Any, gt: Any, mask: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Prediction and ground truth as same-shape float arrays, and the pixels of `mask` whose
    ground-truth depth is valid (finite, positive)."""
    p, g = _as(pred, "pred"), _as(gt, "gt")
    _check_same(p, g, "depth")
    return p, g, _mask(mask, g.shape) & np.isfinite(g) & (g > 0)


def delta1(pred: Any, gt: Any, mask: Any = None) -> float:
    """Percentage of valid pixels with max(pred/gt, gt/pred) < 1.25 (no alignment).

    CHOICE: a non-positive or non-finite prediction counts as a failure. (The official code takes
    the ratio as is, so a negative prediction gives a negative ratio < 1.25 and counts as a hit.)
    """
    p, g, m = _depth_pair(pred, gt, mask)
    if not m.any():
        return float("nan")
    p, g = p[m], g[m]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(p / g, g / p)
    hit = (p > 0) & np.isfinite(p) & (ratio < 1.25)
    return float(100.0 * hit.mean())


def ssi_align(pred: Any, gt: Any, mask: Any = None) -> np.ndarray:
    """Scale-and-shift alignment of `pred` to `gt` (official `ssi`), returned for every pixel.

    Least squares of s·pred + t ≈ gt over the valid pixels whose *unaligned* error |gt - pred| is
    at most the 95% quantile (robust to the 5% worst pixels), with the official 1e-4 ridge.
    CHOICE: `<=` the quantile where the official code uses `<`: with `<` a prediction that is exact
    on over 95% of the pixels leaves nothing to fit (all errors tie at 0) and scores δ1 = 0.
    CHOICE: float64 normal equations (official: float32).
    """
    p, g = _as(pred, "pred"), _as(gt, "gt")
    _check_same(p, g, "depth")
    m = _mask(mask, g.shape) & np.isfinite(g) & np.isfinite(p)
    if not m.any():
        return np.full_like(p, np.nan)
    pm, gm = p[m], g[m]
    err = np.abs(gm - pm)
    keep = err <= np.quantile(err, 1.0 - SSI_TRIM)
    x = np.stack([pm[keep], np.ones(int(keep.sum()))], axis=1)
    a = x.T @ x + SSI_RIDGE * np.eye(2)
    b = x.T @ gm[keep]
    scale, shift = np.linalg.solve(a, b)
    return p * scale + shift


def delta1_ssi(pred_depth: Any, gt_depth: Any, mask: Any = None) -> float:
    """δ1^SSI in percent: δ1 of the scale-and-shift aligned prediction (official d1_ssi)."""
    g = _as(gt_depth, "gt_depth")
    m = _mask(mask, g.shape) & np.isfinite(g) & (g > 0)
    if not m.any():
        return float("nan")
    return delta1(ssi_align(pred_depth, g, m), g, m)


def abs_rel(pred: Any, gt: Any, mask: Any = None) -> float:
    """A.Rel = mean |gt - pred| / gt over valid pixels (metric prediction, no alignment)."""
    p, g, m = _depth_pair(pred, gt, mask)
    if not m.any():
        return float("nan")
    return float(np.mean(np.abs(g[m] - p[m]) / g[m]))


def rmse(pred: Any, gt: Any, mask: Any = None) -> float:
    """RMSE = sqrt(mean (gt - pred)^2) over valid pixels, in the units of the maps (metres)."""
    p, g, m = _depth_pair(pred, gt, mask)
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean((g[m] - p[m]) ** 2)))


# ---------------------------------------------------------------------------------------------
# 3D point-cloud metric
def nearest_distances(query: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Euclidean distance from every query point (N,3) to its nearest point in ref (M,3)."""
    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if len(ref) == 0:
        return np.full(len(query), np.inf)
    if len(query) == 0:
        return np.zeros(0)
    try:
        from scipy.spatial import cKDTree
    except ImportError:  # chunked brute force: fine for 160x120 clouds, slower beyond
        out = np.empty(len(query))
        rr = np.einsum("ij,ij->i", ref, ref)
        step = max(1, 4_000_000 // len(ref))
        for i in range(0, len(query), step):
            q = query[i:i + step]
            d2 = np.einsum("ij,ij->i", q, q)[:, None] + rr[None, :] - 2.0 * q @ ref.T
            out[i:i + step] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
        return out
    dist, _ = cKDTree(ref).query(query, k=1)
    return np.asarray(dist, dtype=np.float64)


def f1_thresholds(max_depth: float, min_threshold: float = F_MIN_THRESHOLD, steps: int = F_STEPS) -> np.ndarray:
    """Distance thresholds of the F1 curve: log-spaced from 1 cm to max_depth / 20 (official)."""
    if not (max_depth > 0 and math.isfinite(max_depth)):
        raise UniK3DError(f"metrics: max_depth must be a positive number, got {max_depth!r}")
    hi = max_depth / 20.0
    if hi <= min_threshold:
        raise UniK3DError(f"metrics: max_depth/20 = {hi:g} must exceed the first threshold {min_threshold:g} m")
    return np.exp(np.linspace(math.log(min_threshold), math.log(hi), steps))


def f1_curve(pred_points: Any, gt_points: Any, mask: Any, max_depth: float,
             min_threshold: float = F_MIN_THRESHOLD, steps: int = F_STEPS) -> dict[str, np.ndarray]:
    """Precision, recall and F1 of the predicted vs GT point clouds at each threshold.

    precision(t) = share of predicted points with a GT point closer than t; recall(t) = share of GT
    points with a predicted point closer than t (strict `<`, official). Both clouds are the valid
    pixels of `mask`; a non-finite predicted point is never within any threshold.
    CHOICE: true Euclidean distances compared with the thresholds. (The official code compares the
    *squared* distances returned by its Chamfer kernel with the thresholds, i.e. it effectively uses
    sqrt(t); the paper states distance thresholds.)
    """
    p, g = _as(pred_points, "pred_points"), _as(gt_points, "gt_points")
    _check_same(p, g, "points")
    if g.shape[-1] != 3:
        raise UniK3DError(f"metrics: points must have a last axis of 3, got shape {g.shape}")
    m = _mask(mask, g.shape[:-1]) & np.isfinite(g).all(-1)
    thr = f1_thresholds(max_depth, min_threshold, steps)
    gp, pp = g[m], p[m]
    finite = np.isfinite(pp).all(-1)
    n = len(gp)
    if n == 0:
        nan = np.full(steps, np.nan)
        return {"thresholds": thr, "precision": nan, "recall": nan, "f1": nan}
    d_pred = np.full(n, np.inf)
    d_pred[finite] = nearest_distances(pp[finite], gp)
    d_gt = nearest_distances(gp, pp[finite])
    precision = (d_pred[None, :] < thr[:, None]).mean(axis=1)
    recall = (d_gt[None, :] < thr[:, None]).mean(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    return {"thresholds": thr, "precision": precision, "recall": recall, "f1": f1}


def f_a(pred_points: Any, gt_points: Any, mask: Any, max_depth: float,
        min_threshold: float = F_MIN_THRESHOLD, steps: int = F_STEPS) -> float:
    """F_A in 0..100: the area under the F1 curve over the log-spaced threshold axis, normalised.

    CHOICE: trapezoids over the threshold index divided by (steps - 1), so a perfect cloud scores
    100. (The official code divides by `steps`, so its maximum is 99.)
    """
    f1 = f1_curve(pred_points, gt_points, mask, max_depth, min_threshold, steps)["f1"]
    if np.isnan(f1).any():
        return float("nan")
    return float(100.0 * np.sum((f1[1:] + f1[:-1]) / 2.0) / (len(f1) - 1))


# ---------------------------------------------------------------------------------------------
# camera (ray) metric
def angular_errors_deg(pred_rays: Any, gt_rays: Any, mask: Any = None) -> np.ndarray:
    """Angle in degrees between predicted and GT rays at each valid pixel (1-D array).

    CHOICE: atan2(|a×b|, a·b) of the normalised rays, which is accurate for small angles; the
    official arccos of the clipped cosine (|cos| ≤ 1 - 1e-6) has a floor of 0.08°, below the
    first 0.5° threshold, so ρ_A is the same. A non-finite prediction gives NaN (never a hit).
    """
    p, g = _as(pred_rays, "pred_rays"), _as(gt_rays, "gt_rays")
    _check_same(p, g, "rays")
    if g.shape[-1] != 3:
        raise UniK3DError(f"metrics: rays must have a last axis of 3, got shape {g.shape}")
    m = _mask(mask, g.shape[:-1]) & np.isfinite(g).all(-1) & (np.linalg.norm(g, axis=-1) > 0)
    p, g = p[m], g[m]
    pn = p / np.maximum(np.linalg.norm(p, axis=-1, keepdims=True), 1e-12)
    gn = g / np.linalg.norm(g, axis=-1, keepdims=True)
    cross = np.linalg.norm(np.cross(pn, gn), axis=-1)
    dot = np.sum(pn * gn, axis=-1)
    err = np.degrees(np.arctan2(cross, dot))
    err[~np.isfinite(p).all(-1) | (np.linalg.norm(p, axis=-1) == 0)] = np.nan
    return err


def rho_curve(errors_deg: Any, max_deg: float, min_deg: float = RHO_MIN_DEG,
              steps: int = RHO_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """Thresholds linspace(min_deg, max_deg, steps) and the share of errors ≤ each (official)."""
    e = np.asarray(errors_deg, dtype=np.float64).ravel()
    th = np.linspace(min_deg, max_deg, steps)
    if e.size == 0:
        return th, np.full(steps, np.nan)
    with np.errstate(invalid="ignore"):
        frac = (e[None, :] <= th[:, None]).mean(axis=1)
    return th, frac


def rho_a(pred_rays: Any, gt_rays: Any, mask: Any, max_deg: float,
          min_deg: float = RHO_MIN_DEG, steps: int = RHO_STEPS) -> float:
    """ρ_A in 0..100: trapezoidal area under the angular-error curve / (max_deg - min_deg)."""
    th, frac = rho_curve(angular_errors_deg(pred_rays, gt_rays, mask), max_deg, min_deg, steps)
    if np.isnan(frac).any():
        return float("nan")
    area = np.sum((frac[1:] + frac[:-1]) / 2.0 * np.diff(th))
    return float(100.0 * area / (max_deg - min_deg))


# ---------------------------------------------------------------------------------------------
def _nearest_resize_index(n_in: int, n_out: int) -> np.ndarray:
    # torch "nearest-exact": source = floor((dst + 0.5) * in / out)
    return np.minimum(((np.arange(n_out) + 0.5) * (n_in / n_out)).astype(np.int64), n_in - 1)


def _subsample(mask: np.ndarray, *maps: np.ndarray, max_points: int) -> tuple[np.ndarray, ...]:
    """Official eval_3d: nearest-resample the maps so that about max_points pixels remain valid."""
    n = int(mask.sum())
    if n <= max_points:
        return (mask, *maps)
    ratio = math.sqrt(max_points / n)
    h, w = mask.shape
    rows = _nearest_resize_index(h, max(1, int(h * ratio)))
    cols = _nearest_resize_index(w, max(1, int(w * ratio)))
    return tuple(a[rows][:, cols] for a in (mask, *maps))


def evaluate_sample(pred: Mapping[str, Any], gt: Mapping[str, Any], group: str,
                    max_depth: float) -> dict[str, Any]:
    """All paper metrics for one sample → {"group", "delta1_ssi", "F_A", "rho_A", "abs_rel", "rmse"}.

    pred: "points" (H,W,3) in the OpenCV camera frame; optional "rays" (else the normalised
    points), "depth" (else points z), "distance" (else |points|).
    gt: "rays" (H,W,3, NaN where none) and "distance" (H,W); optional "points" (else rays x
    distance), "depth" (else points z), "mask" (H,W bool).
    max_depth: the dataset's maximum depth (m): F1 thresholds reach max_depth / 20 and pixels
    farther than it are ignored (official: 0 < gt ≤ max_depth).

    CHOICE: δ1^SSI, A.Rel and RMSE use z-depth for S.FoV (as the official pinhole benchmarks) but the
    radial distance for L.FoV and Pano, where z-depth is not defined beyond 90° off-axis (the paper's
    own argument for its spherical output space).
    """
    if group not in GROUPS:
        raise UniK3DError(f"metrics: group must be one of {', '.join(GROUPS)}, got {group!r}")
    if "points" not in pred:
        raise UniK3DError("metrics: prediction has no 'points'")
    for key in ("rays", "distance"):
        if key not in gt and not (key == "distance" and "points" in gt):
            raise UniK3DError(f"metrics: ground truth has no {key!r}")
    p_pts = _as(pred["points"], "pred points")
    g_rays = _as(gt["rays"], "gt rays")
    if p_pts.shape != g_rays.shape or p_pts.ndim != 3 or p_pts.shape[-1] != 3:
        raise UniK3DError(f"metrics: prediction points {p_pts.shape} and GT rays {g_rays.shape} "
                          f"must both be (H, W, 3)")
    g_dist = _as(gt["distance"], "gt distance") if "distance" in gt else \
        np.linalg.norm(_as(gt["points"], "gt points"), axis=-1)
    g_pts = _as(gt["points"], "gt points") if "points" in gt else g_rays * g_dist[..., None]
    g_depth = _as(gt["depth"], "gt depth") if "depth" in gt else g_pts[..., 2]
    p_rays = _as(pred["rays"], "pred rays") if "rays" in pred else p_pts
    p_depth = _as(pred["depth"], "pred depth") if "depth" in pred else p_pts[..., 2]
    p_dist = _as(pred["distance"], "pred distance") if "distance" in pred else np.linalg.norm(p_pts, axis=-1)

    use_depth = group == "S.FoV"
    g_range, p_range = (g_depth, p_depth) if use_depth else (g_dist, p_dist)
    shape = g_rays.shape[:2]
    for name, arr in (("gt distance", g_dist), ("gt depth", g_depth), ("pred depth", p_depth),
                      ("pred distance", p_dist)):
        if arr.shape != shape:
            raise UniK3DError(f"metrics: {name} has shape {arr.shape}, expected {shape}")
    mask = _mask(gt.get("mask"), shape, "gt mask")
    with np.errstate(invalid="ignore"):
        mask = (mask & np.isfinite(g_range) & (g_range > 0) & (g_range <= max_depth)
                & np.isfinite(g_pts).all(-1) & np.isfinite(g_rays).all(-1))

    m3, gp3, pp3, gr3, pr3 = _subsample(mask, g_pts, p_pts, g_rays, p_rays, max_points=MAX_POINTS_3D)
    return {
        "group": group,
        "delta1_ssi": delta1_ssi(p_range, g_range, mask),
        "F_A": f_a(pp3, gp3, m3, max_depth),
        "rho_A": rho_a(pr3, gr3, m3, RHO_MAX_DEG[group]),
        "abs_rel": abs_rel(p_range, g_range, mask),
        "rmse": rmse(p_range, g_range, mask),
    }


def aggregate(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean of each metric over the samples of each group, plus "All" (mean over every sample).

    Each row needs a "group" key (as `evaluate_sample` returns); NaN values (e.g. a sample with no
    valid pixel) are left out of the mean; "n" is the number of samples in the group.
    CHOICE: "All" averages samples, not groups.
    """
    rows = list(rows)
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        if "group" not in r:
            raise UniK3DError("metrics: every row needs a 'group'")
        groups.setdefault(str(r["group"]), []).append(r)
    order = [g for g in GROUPS if g in groups] + sorted(g for g in groups if g not in GROUPS)
    out: dict[str, dict[str, float]] = {}

    def summarise(rs: list[Mapping[str, Any]]) -> dict[str, float]:
        names = [k for k in METRICS if any(k in r for r in rs)]
        names += sorted({k for r in rs for k in r if k not in METRICS and k != "group"
                         and isinstance(r[k], (int, float, np.floating))})
        res: dict[str, float] = {}
        for k in names:
            vals = np.array([float(r[k]) for r in rs if k in r], dtype=np.float64)
            vals = vals[np.isfinite(vals)]
            res[k] = float(vals.mean()) if vals.size else float("nan")
        res["n"] = float(len(rs))
        return res

    for g in order:
        out[g] = summarise(groups[g])
    if rows:
        out["All"] = summarise(rows)
    return out
