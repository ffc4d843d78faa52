"""Where a point lands in a frame of a shot, for any lens: through a fitted pinhole when the
frame's rays are one, otherwise through the frame's own grid of rays. Pure numpy (no bpy).

The ray-grid projection finds, for each direction, the grid position whose (bilinearly
interpolated) ray points that way: a start looked up on a cube map of directions (each cell holds
its nearest ray of a subsampled grid), then a few Gauss-Newton steps in grid coordinates. It needs
no lens model, so fisheyes, panoramas and the network's own distortions project as they were
predicted. A direction no ray of the frame comes close to
(outside a fisheye's circle, behind a pinhole) does not project.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..geometry.sampling import CV_TO_LOCAL

Projector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
COARSE_RAYS = 1024   # rays of the subsampled grid the search starts from
CUBE_CELLS = 64      # per cube-map face side: the table a query starts from (1.4° cells)
STEPS = 5            # Gauss-Newton steps filling that table
QUERY_STEPS = 2      # and from its cell to a query's answer
CHUNK = 1 << 17      # directions refined at a time
TOLERANCE = 0.1      # of a grid cell's angle: how close the found ray must be


def fit_pinhole_grid(local: np.ndarray, rows: np.ndarray, cols: np.ndarray
                     ) -> tuple[np.ndarray, float] | None:
    """(fx, fy, cx, cy) and the rms residual in pixels of a pinhole through a frame's grid of
    camera-local (Blender axes) points; None when too few points look forward."""
    gh, gw = len(rows), len(cols)
    p = np.asarray(local, np.float64).reshape(gh, gw, 3) * CV_TO_LOCAL
    r, c = np.meshgrid(rows + 0.5, cols + 0.5, indexing="ij")
    ok = p[..., 2] > 1e-9
    if ok.sum() < 6:
        return None
    a, b = p[..., 0][ok] / p[..., 2][ok], p[..., 1][ok] / p[..., 2][ok]
    sx = np.polyfit(a, c[ok], 1)
    sy = np.polyfit(b, r[ok], 1)
    res = np.sqrt(np.mean((np.polyval(sx, a) - c[ok]) ** 2 + (np.polyval(sy, b) - r[ok]) ** 2))
    return np.array([sx[0], sy[0], sx[1], sy[1]]), float(res)


def projection(local: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
    """(fx, fy, cx, cy) to project into a frame, or None when its rays are too far from a
    pinhole to project reliably (rms residual over 1 % of the picture's larger side, at least
    half a pixel: a frame's lens is fitted as a pinhole anyway, see camera_fit.fit_pinhole)."""
    fit = fit_pinhole_grid(local, rows, cols)
    if fit is None or fit[1] > max(0.5, 0.01 * (max(rows[-1], cols[-1]) + 1)):
        return None
    return fit[0]


def grid_rays(local: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """(gh, gw, 3) unit OpenCV rays of a frame's camera-local grid points (Blender axes); NaN
    where the grid has no point (it keeps those at the camera centre)."""
    p = np.asarray(local, np.float64).reshape(len(rows), len(cols), 3) * CV_TO_LOCAL
    n = np.linalg.norm(p, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, p / n, np.nan)


def _pack(rays: np.ndarray) -> np.ndarray:
    """(gh, gw, 4) float32: the ray where the grid has one (else 0) and a 1/0 'has a ray'."""
    known = np.isfinite(rays).all(axis=2, keepdims=True)
    return np.concatenate([np.where(known, rays, 0.0), known], axis=2).astype(np.float32)


def _bilinear(packed: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The unit ray at grid position (u, v), bilinear over the corners that have a ray (the rest
    reweighted, so the cells along a fisheye's circle still interpolate); NaN where none has."""
    gh, gw = packed.shape[:2]
    c = np.clip(np.floor(u).astype(np.int64), 0, max(gw - 2, 0))
    r = np.clip(np.floor(v).astype(np.int64), 0, max(gh - 2, 0))
    c1, r1 = np.minimum(c + 1, gw - 1), np.minimum(r + 1, gh - 1)
    fu, fv = (u - c).astype(np.float32)[:, None], (v - r).astype(np.float32)[:, None]
    out = ((1 - fv) * ((1 - fu) * packed[r, c] + fu * packed[r, c1])
           + fv * ((1 - fu) * packed[r1, c] + fu * packed[r1, c1]))[:, :3].astype(np.float64)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, out / norm, np.nan)


def _gauss_newton(packed: np.ndarray, d: np.ndarray, u: np.ndarray, v: np.ndarray, steps: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v) refined so the grid's ray there points along d, and whether it does (within
    TOLERANCE of a cell's angle)."""
    gh, gw = packed.shape[:2]
    h = 0.5
    for _ in range(steps):
        r0 = _bilinear(packed, u, v)
        ju = (_bilinear(packed, np.minimum(u + h, gw - 1), v) - _bilinear(packed, np.maximum(u - h, 0), v)) / (2 * h)
        jv = (_bilinear(packed, u, np.minimum(v + h, gh - 1)) - _bilinear(packed, u, np.maximum(v - h, 0))) / (2 * h)
        e = d - r0
        # 2×2 normal equations per point: [ju jv]ᵀ[ju jv] δ = [ju jv]ᵀ e.
        a, b, c = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
        p, q = (ju * e).sum(1), (jv * e).sum(1)
        det = a * c - b * b
        with np.errstate(invalid="ignore", divide="ignore"):
            du = np.where(np.abs(det) > 1e-18, (c * p - b * q) / det, 0.0)
            dv = np.where(np.abs(det) > 1e-18, (a * q - b * p) / det, 0.0)
        du, dv = np.nan_to_num(np.clip(du, -4, 4)), np.nan_to_num(np.clip(dv, -4, 4))
        u, v = np.clip(u + du, 0, gw - 1), np.clip(v + dv, 0, gh - 1)
    found = _bilinear(packed, u, v)
    cell = np.maximum(np.linalg.norm(_bilinear(packed, np.minimum(u + 1, gw - 1), v) - found, axis=1),
                      np.linalg.norm(_bilinear(packed, u, np.minimum(v + 1, gh - 1)) - found, axis=1))
    with np.errstate(invalid="ignore"):
        ok = np.linalg.norm(found - d, axis=1) <= TOLERANCE * np.maximum(cell, 1e-9)
    return u, v, ok


def _cube_bins(d: np.ndarray, k: int) -> np.ndarray:
    """The cell of each unit direction on a cube map of 6 × k × k cells (any direction)."""
    major = np.argmax(np.abs(d), axis=1)
    rows = np.arange(len(d))
    m = d[rows, major]
    others = np.stack([d[rows, (major + 1) % 3], d[rows, (major + 2) % 3]], 1) / np.abs(m)[:, None]
    ij = np.clip(((others + 1.0) * 0.5 * k).astype(np.int64), 0, k - 1)
    return ((major * 2 + (m > 0)) * k + ij[:, 0]) * k + ij[:, 1]


def _cube_centres(k: int) -> np.ndarray:
    """Unit directions of the cube map's cell centres, in `_cube_bins` order."""
    t = (np.arange(k) + 0.5) / k * 2.0 - 1.0
    a, b = np.meshgrid(t, t, indexing="ij")
    out = np.zeros((3, 2, k, k, 3))
    for major in range(3):
        for positive in (0, 1):
            face = out[major, positive]
            face[..., major] = 1.0 if positive else -1.0
            face[..., (major + 1) % 3] = a
            face[..., (major + 2) % 3] = b
    flat = out.reshape(-1, 3)
    return flat / np.linalg.norm(flat, axis=1, keepdims=True)


def ray_grid_projector(rays: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> Projector:
    """Projection through a (gh, gw, 3) grid of unit rays sampled at pixel `rows` × `cols`."""
    gh, gw = rays.shape[:2]
    packed = _pack(rays)
    col_px, row_px = cols.astype(np.float64) + 0.5, rows.astype(np.float64) + 0.5
    step = max(1, int(round(np.sqrt(gh * gw / COARSE_RAYS))))
    cr, cc = np.meshgrid(np.arange(0, gh, step), np.arange(0, gw, step), indexing="ij")
    coarse = rays[::step, ::step].reshape(-1, 3)
    known = np.isfinite(coarse).all(axis=1)
    coarse, cr, cc = coarse[known], cr.reshape(-1)[known], cc.reshape(-1)[known]
    table = None
    if len(coarse):
        # Once per frame: the grid position of every cube-map cell's centre (from its nearest
        # coarse ray, refined), so a query starts next to its answer and needs few steps.
        centres = _cube_centres(CUBE_CELLS)
        best = np.argmax(centres @ coarse.T, axis=1)
        tu, tv, _ = _gauss_newton(packed, centres, cc[best].astype(np.float64),
                                  cr[best].astype(np.float64), STEPS)
        table = (tu, tv)

    def project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = np.asarray(points, np.float64)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        n = len(d)
        x, y, ok = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, bool)
        if table is None:
            return x, y, ok
        finite = np.flatnonzero(np.isfinite(d).all(axis=1))
        for lo in range(0, len(finite), CHUNK):  # bounded temporaries on a big voxel grid
            idx = finite[lo:lo + CHUNK]
            cell = _cube_bins(d[idx], CUBE_CELLS)
            u, v, good = _gauss_newton(packed, d[idx], table[0][cell], table[1][cell], QUERY_STEPS)
            x[idx], y[idx], ok[idx] = np.interp(u, np.arange(gw), col_px), np.interp(v, np.arange(gh), row_px), good
        return x, y, ok

    return project


def frame_projector(local: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> Projector | None:
    """A projector of OpenCV camera-frame points into this frame's pixels (x right, y down from
    the top-left corner): a pinhole when the rays fit one, else the frame's ray grid. None when
    the frame has too few rays."""
    fit = projection(local, rows, cols)
    if fit is not None:
        fx, fy, cx, cy = fit

        def pinhole(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            p = np.asarray(points, np.float64)
            ahead = p[:, 2] > 1e-6
            z = np.where(ahead, p[:, 2], 1.0)
            return fx * p[:, 0] / z + cx, fy * p[:, 1] / z + cy, ahead

        return pinhole
    rays = grid_rays(local, rows, cols)
    if np.isfinite(rays).all(axis=2).sum() < 6:
        return None
    return ray_grid_projector(rays, rows, cols)
