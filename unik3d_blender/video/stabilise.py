"""Temporal scale stabilisation of a shot's per-frame geometry. Pure numpy (no bpy).

A per-frame metric depth network gets each frame's overall scale a little wrong, independently
frame to frame, which shows as the set breathing. How each frame's scale relates to the
previous frame's is measured by one robust ratio on reliable pixels (confidence at or below the
frame's median: UniK3D's confidence is an uncertainty, larger = less reliable):
  - with a known camera motion (the shot follows a tracked camera), the previous frame's points
    are carried into the world, projected into this frame (through a pinhole, or this frame's own
    rays for a fisheye or a panorama: project.py), and their distance from this camera
    compared with this frame's predicted distance there — the same world points, so the camera's
    own motion is not mistaken for a change of scale;
  - without one, the same pixels are compared (right for the static, slowly moving parts of the view that dominate a
    robust median).
Chained, the ratios give every frame's log scale relative to the first; each frame is then scaled
to the centred moving average of its neighbours' (WINDOW frames): the frame-to-frame noise goes,
the network's metric scale, averaged locally, stays. Nothing is anchored on one frame, and the
chain's own measurement errors cannot drift the scale further than one window's average.
"""
from __future__ import annotations

import numpy as np

from .. import choices
from ..geometry.sampling import CV_TO_LOCAL
from .project import frame_projector
from .solve_scale import sample_distance

MODES = choices.values(choices.STABILISE)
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
    project = None if prev_pose is None or pose is None else frame_projector(local, rows, cols)
    if project is None:  # no camera motion known (or no rays to project into): the same pixels
        both = _reliable(prev_local, prev_conf) & _reliable(local, conf)
        idx = _thin(both)
        if len(idx) < 16:
            return None
        r = np.linalg.norm(prev_local[idx], axis=1) / np.linalg.norm(local[idx], axis=1)
        return float(np.median(r))
    idx = _thin(_reliable(prev_local, prev_conf))
    if len(idx) < 16:
        return None
    world = prev_local[idx] @ prev_pose[:3, :3].T + prev_pose[:3, 3]
    rel = (world - pose[:3, 3]) @ pose[:3, :3]
    x, y, ahead = project(rel * CV_TO_LOCAL)
    dist = np.linalg.norm(local, axis=1)
    dist[~_reliable(local, conf)] = np.nan
    seen = sample_distance(dist.reshape(len(rows), len(cols)), rows, cols, x, y)
    here = np.linalg.norm(rel, axis=1)
    ok = ahead & np.isfinite(seen) & (seen > 0)
    if ok.sum() < 16:
        return None
    r = here[ok] / seen[ok]
    # Occlusions and things that moved give ratios far off; the median ignores them.
    return float(np.median(r))


def moving_average(values: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Centred moving average over `window` frames (shorter at the ends), along axis 0."""
    values = np.asarray(values, np.float64)
    half = max(0, int(window) // 2)
    return np.array([values[max(0, k - half): k + half + 1].mean(axis=0)
                     for k in range(len(values))])


def smooth_intrinsics(fits: list) -> list:
    """(fx, fy, cx, cy) per frame (None where a frame had no pinhole fit) → the centred moving
    average of the fitted frames' (log focal lengths, principal point); None stays None."""
    idx = [k for k, f in enumerate(fits) if f is not None]
    if not idx:
        return list(fits)
    arr = np.array([fits[k] for k in idx], np.float64)
    arr[:, :2] = np.log(arr[:, :2])
    sm = moving_average(arr)
    sm[:, :2] = np.exp(sm[:, :2])
    out = list(fits)
    for j, k in enumerate(idx):
        out[k] = sm[j]
    return out


def reproject(local: np.ndarray, rows: np.ndarray, cols: np.ndarray,
              intrinsics: np.ndarray) -> np.ndarray:
    """Camera-local grid points (Blender axes) with their distances kept and their rays those of
    the pinhole `intrinsics` (fx, fy, cx, cy) at the grid's pixel centres."""
    fx, fy, cx, cy = intrinsics
    r, c = np.meshgrid(rows + 0.5, cols + 0.5, indexing="ij")
    d = np.stack([(c.ravel() - cx) / fx, (r.ravel() - cy) / fy, np.ones(r.size)], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dist = np.linalg.norm(np.asarray(local, np.float64), axis=1, keepdims=True)
    return d * CV_TO_LOCAL * dist


def adjusted_lens(lens: dict, old: np.ndarray, new: np.ndarray, width: int, height: int) -> dict:
    """A `camera_fit.fit_pinhole` lens moved from intrinsics `old` to `new`: the focal length in
    proportion, the shift by the principal point's move (Blender's shift is in units of the
    larger picture side; +x shows more of the right, +y more of the top)."""
    side = float(max(width, height))
    out = dict(lens)
    out["lens"] = float(lens["lens"]) * float(new[0] / old[0])
    out["shift_x"] = float(lens["shift_x"]) + float(old[2] - new[2]) / side
    out["shift_y"] = float(lens["shift_y"]) + float(new[3] - old[3]) / side
    out["hfov_deg"] = float(np.degrees(2 * np.arctan(width / (2 * new[0]))))
    return out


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
