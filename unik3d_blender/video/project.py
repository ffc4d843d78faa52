"""Where a point lands in a frame of a shot, for any lens: through a fitted pinhole when the
frame's rays are one, otherwise through the frame's own grid of rays. Pure numpy (no bpy).

The ray-grid projection finds, for each direction, the grid position whose (bilinearly
interpolated) ray points that way: a coarse search over a subsampled grid, then a few Gauss-Newton
steps in grid coordinates. It needs no lens model, so fisheyes, panoramas and the network's own
distortions project as they were predicted. A direction no ray of the frame comes close to
(outside a fisheye's circle, behind a pinhole) does not project.
"""
from __future__ import annotations

from typing import Callable

import numpy as np


Projector = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]
COARSE_RAYS = 1024   # rays of the subsampled grid the search starts from
STEPS = 5            # Gauss-Newton steps
TOLERANCE = 0.1      # of a grid cell's angle: how close the found ray must be
CV_TO_LOCAL = np.array([1.0, -1.0, -1.0])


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


def _bilinear(rays: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    gh, gw = rays.shape[:2]
    c = np.clip(np.floor(u).astype(np.int64), 0, max(gw - 2, 0))
    r = np.clip(np.floor(v).astype(np.int64), 0, max(gh - 2, 0))
    c1, r1 = np.minimum(c + 1, gw - 1), np.minimum(r + 1, gh - 1)
    fu, fv = (u - c)[:, None], (v - r)[:, None]
    out = np.zeros((len(u), 3))
    # Corners without a ray (outside a fisheye's circle) are left out and the rest reweighted, so
    # the cells along the circle's edge still interpolate.
    for ray, w in ((rays[r, c], (1 - fv) * (1 - fu)), (rays[r, c1], (1 - fv) * fu),
                   (rays[r1, c], fv * (1 - fu)), (rays[r1, c1], fv * fu)):
        known = np.isfinite(ray).all(axis=1, keepdims=True)
        out += np.where(known, ray, 0.0) * np.where(known, w, 0.0)
    norm = np.linalg.norm(out, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, out / norm, np.nan)


def ray_grid_projector(rays: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> Projector:
    """Projection through a (gh, gw, 3) grid of unit rays sampled at pixel `rows` × `cols`."""
    gh, gw = rays.shape[:2]
    step = max(1, int(round(np.sqrt(gh * gw / COARSE_RAYS))))
    coarse = rays[::step, ::step]
    cr, cc = np.meshgrid(np.arange(0, gh, step), np.arange(0, gw, step), indexing="ij")
    flat = coarse.reshape(-1, 3)
    known = np.isfinite(flat).all(axis=1)
    flat, cr, cc = flat[known], cr.reshape(-1)[known], cc.reshape(-1)[known]
    col_px, row_px = cols.astype(np.float64) + 0.5, rows.astype(np.float64) + 0.5

    def project(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = np.asarray(points, np.float64)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)
        n = len(d)
        if not len(flat) or not n:
            return np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, bool)
        best = np.argmax(d @ flat.T, axis=1)
        u, v = cc[best].astype(np.float64), cr[best].astype(np.float64)
        h = 0.5
        for _ in range(STEPS):
            r0 = _bilinear(rays, u, v)
            ju = (_bilinear(rays, np.minimum(u + h, gw - 1), v)
                  - _bilinear(rays, np.maximum(u - h, 0), v)) / (2 * h)
            jv = (_bilinear(rays, u, np.minimum(v + h, gh - 1))
                  - _bilinear(rays, u, np.maximum(v - h, 0))) / (2 * h)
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
        found = _bilinear(rays, u, v)
        cell = np.linalg.norm(_bilinear(rays, np.minimum(u + 1, gw - 1), v) - found, axis=1)
        cell = np.maximum(cell, np.linalg.norm(_bilinear(rays, u, np.minimum(v + 1, gh - 1)) - found, axis=1))
        with np.errstate(invalid="ignore"):
            ok = np.linalg.norm(found - d, axis=1) <= TOLERANCE * np.maximum(cell, 1e-9)
        x = np.interp(u, np.arange(gw), col_px)
        y = np.interp(v, np.arange(gh), row_px)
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
