"""Temporal scale stabilisation of a shot's per-frame geometry. Pure numpy (no bpy).

A per-frame metric depth network gets each frame's overall scale a little wrong, independently
frame to frame, which shows as the set breathing. Each frame's distances are aligned to the
previous (already aligned) frame by one robust factor, measured on reliable pixels (confidence at
or below the frame's median: UniK3D's confidence is an uncertainty, larger = less reliable):
  - with a known camera motion (the shot follows a tracked camera), the previous frame's points
    are carried into the world, projected into this frame, and their distance from this camera
    compared with this frame's predicted distance there — the same world points, so the camera's
    own motion is not mistaken for a change of scale;
  - without one, the same pixels are compared (right for the static, slowly moving parts of the
    view that dominate a robust median).
Only part of that ratio is applied (factor = ratio^BLEND): the aligned log scale is then an
exponential moving average of the raw ones, so frame-to-frame noise shrinks while the shot's
average scale (the network's metric estimate) is kept and cannot drift away as it would if every
frame were glued fully to the one before.
"""
from __future__ import annotations

import numpy as np

from .fuse import CV_TO_LOCAL, fit_pinhole_grid
from .solve_scale import sample_distance

MODES = ("off", "scale")
# Weight of the previous frame in the moving average of log scales: a window of ~1/(1 − 0.8) =
# 5 frames, which cuts independent per-frame scale noise to ~√((1 − 0.8)/(1 + 0.8)) ≈ 1/3 and
# lags a real, steady change of scale by ~4 frames (the camera's motion is not such a change).
BLEND = 0.8
MAX_POINTS = 20_000  # matched points per frame pair: plenty for a median


def _reliable(local: np.ndarray, confidence: np.ndarray | None) -> np.ndarray:
    ok = np.isfinite(local).all(axis=1) & np.any(local != 0.0, axis=1)
    if confidence is not None:
        c = np.asarray(confidence, np.float64)
        finite = np.isfinite(c) & ok
        if finite.sum() >= 16:
            ok &= np.where(np.isfinite(c), c <= np.median(c[finite]), False)
    return ok


def _thin(mask: np.ndarray) -> np.ndarray:
    idx = np.flatnonzero(mask)
    if len(idx) > MAX_POINTS:
        idx = idx[:: int(np.ceil(len(idx) / MAX_POINTS))]
    return idx


def pair_ratio(prev_local: np.ndarray, local: np.ndarray, rows: np.ndarray, cols: np.ndarray,
               prev_conf: np.ndarray | None = None, conf: np.ndarray | None = None,
               prev_pose: np.ndarray | None = None, pose: np.ndarray | None = None) -> float | None:
    """Robust ratio (previous frame's scale / this frame's) from camera-local grid points
    (Blender camera axes) of two frames; None when too few points match."""
    prev_local = np.asarray(prev_local, np.float64)
    local = np.asarray(local, np.float64)
    if prev_pose is None or pose is None:
        both = _reliable(prev_local, prev_conf) & _reliable(local, conf)
        idx = _thin(both)
        if len(idx) < 16:
            return None
        r = np.linalg.norm(prev_local[idx], axis=1) / np.linalg.norm(local[idx], axis=1)
        return float(np.median(r))
    fit = fit_pinhole_grid(local, rows, cols)
    if fit is None or fit[1] > 0.5:
        return None
    fx, fy, cx, cy = fit[0]
    idx = _thin(_reliable(prev_local, prev_conf))
    if len(idx) < 16:
        return None
    world = prev_local[idx] @ prev_pose[:3, :3].T + prev_pose[:3, 3]
    rel = (world - pose[:3, 3]) @ pose[:3, :3]
    cv = rel * CV_TO_LOCAL
    ahead = cv[:, 2] > 1e-6
    z = np.where(ahead, cv[:, 2], 1.0)
    dist = np.linalg.norm(local, axis=1)
    dist[~_reliable(local, conf)] = np.nan
    seen = sample_distance(dist.reshape(len(rows), len(cols)), rows, cols,
                           fx * cv[:, 0] / z + cx, fy * cv[:, 1] / z + cy)
    here = np.linalg.norm(rel, axis=1)
    ok = ahead & np.isfinite(seen) & (seen > 0)
    if ok.sum() < 16:
        return None
    r = here[ok] / seen[ok]
    # Occlusions and things that moved give ratios far off; the median ignores them.
    return float(np.median(r))


def frame_factor(ratio: float | None, blend: float = BLEND) -> float:
    """The factor applied to a frame given its ratio to the previous aligned frame."""
    if ratio is None or not np.isfinite(ratio) or ratio <= 0:
        return 1.0
    return float(np.exp(blend * np.log(ratio)))
