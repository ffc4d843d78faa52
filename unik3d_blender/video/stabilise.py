"""Temporal scale stabilisation of a shot's per-frame geometry. Pure numpy (no bpy).

A per-frame metric depth network gets each frame's overall scale a little wrong, independently
frame to frame, which shows as the set breathing. How each frame's scale relates to the
previous frame's is measured by one robust ratio on reliable pixels (confidence at or below the
frame's median: UniK3D's confidence is an uncertainty, larger = less reliable):
  - with a known camera motion (the shot follows a tracked camera), the previous frame's points
    are carried into the world, projected into this frame, and their distance from this camera
    compared with this frame's predicted distance there — the same world points, so the camera's
    own motion is not mistaken for a change of scale;
  - without one (or when this frame's rays are too far from a pinhole to project into), the same
    pixels are compared (right for the static, slowly moving parts of the view that dominate a
    robust median).
Chained, the ratios give every frame's log scale relative to the first; each frame is then scaled
to the centred moving average of its neighbours' (WINDOW frames): the frame-to-frame noise goes,
the network's metric scale, averaged locally, stays. Nothing is anchored on one frame, and the
chain's own measurement errors cannot drift the scale further than one window's average.
"""
from __future__ import annotations

import numpy as np

from .fuse import CV_TO_LOCAL, projection
from .solve_scale import sample_distance

MODES = ("off", "scale")
# Frames in the centred moving average: independent per-frame scale noise shrinks by ~√9 = 3,
# and a real change of the network's scale slower than ~a third of a second at 24 fps is kept.
WINDOW = 9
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
    fit = None if prev_pose is None or pose is None else projection(local, rows, cols)
    if fit is None:  # no camera motion known, or no pinhole to project with: the same pixels
        both = _reliable(prev_local, prev_conf) & _reliable(local, conf)
        idx = _thin(both)
        if len(idx) < 16:
            return None
        r = np.linalg.norm(prev_local[idx], axis=1) / np.linalg.norm(local[idx], axis=1)
        return float(np.median(r))
    fx, fy, cx, cy = fit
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


def factors(ratios: list, window: int = WINDOW) -> np.ndarray:
    """Per-frame factors from the ratios between consecutive frames (`ratios[k]`: frame k−1's
    scale over frame k's, k ≥ 1; None where it could not be measured: taken as no change)."""
    logs = np.array([np.log(r) if r is not None and np.isfinite(r) and r > 0 else 0.0
                     for r in ratios[1:]], np.float64)
    chain = np.concatenate([[0.0], np.cumsum(logs)])  # log scale that aligns frame k to frame 0
    half = max(0, int(window) // 2)
    n = len(chain)
    smooth = np.array([chain[max(0, k - half): k + half + 1].mean() for k in range(n)])
    return np.exp(chain - smooth)
