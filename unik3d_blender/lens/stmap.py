"""ST-maps between the plate's lens (the predicted ray field) and a pinhole, for Nuke, Fusion or
Resolve: 32-bit float EXR, red = normalised source x, green = normalised source y, origin at the
bottom-left (pixel centre i at (i + 0.5) / width), alpha = 1 where the pixel maps.

* undistort (target-pinhole sized): for each pixel of the pinhole image, where to read the plate;
* redistort (plate sized): for each plate pixel, where to read the pinhole image (CG rendered
  through the pinhole goes back onto the plate).

The target pinhole is the rig's own camera when it is one, else the pinhole fitted to the rays
(`camera_fit.fit_pinhole`), optionally with overscan (a margin on each side, same focal length).
The undistort map inverts the plate's projection numerically (Newton steps on the bilinearly
interpolated plate → pinhole map), numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import AddonError

STMAP_FILES = ("undistort", "redistort")


@dataclass(frozen=True)
class Pinhole:
    """A pinhole in pixels: u = fx·x/z + cx, v = fy·y/z + cy (OpenCV frame, continuous pixel
    coordinates, pixel centre i at i + 0.5), image width × height."""
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def project(self, rays: np.ndarray) -> np.ndarray:
        """(…,3) rays → (…,2) pixel coordinates; NaN for rays not in front (z ≤ 0.01)."""
        z = rays[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            front = z > 1e-2
            u = np.where(front, self.fx * rays[..., 0] / z + self.cx, np.nan)
            v = np.where(front, self.fy * rays[..., 1] / z + self.cy, np.nan)
        return np.stack([u, v], axis=-1)

    def with_overscan(self, overscan: float) -> "Pinhole":
        """The same lens on a frame larger by `overscan` × its size on each side."""
        mx, my = int(round(overscan * self.width)), int(round(overscan * self.height))
        return Pinhole(self.fx, self.fy, self.cx + mx, self.cy + my, self.width + 2 * mx, self.height + 2 * my)


def pinhole_from_rays(rays: np.ndarray) -> Pinhole:
    """The pinhole (fx, fy, cx, cy) that best explains pinhole `rays` (H,W,3) in least squares:
    x/z = (u − cx)/fx per column, y/z likewise per row."""
    h, w = rays.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    z = rays[..., 2]
    ok = np.isfinite(rays).all(axis=-1) & (z > 1e-3)
    if ok.sum() < 8:
        raise AddonError("too few forward rays to define a pinhole")
    a, b = rays[..., 0][ok] / z[ok], rays[..., 1][ok] / z[ok]
    # a = (u − cx)/fx → u = fx·a + cx
    fx, cx = np.linalg.lstsq(np.stack([a, np.ones_like(a)], 1), u[ok], rcond=None)[0]
    fy, cy = np.linalg.lstsq(np.stack([b, np.ones_like(b)], 1), v[ok], rcond=None)[0]
    return Pinhole(float(fx), float(fy), float(cx), float(cy), w, h)


def _bilinear(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an (H,W,C) field sampled at pixel centres, at continuous pixel
    coordinates (x, y); linear extrapolation within the border cells."""
    h, w = field.shape[:2]
    fx, fy = x - 0.5, y - 0.5
    i0 = np.clip(np.floor(fy).astype(np.int64), 0, h - 2)
    j0 = np.clip(np.floor(fx).astype(np.int64), 0, w - 2)
    ty, tx = (fy - i0)[..., None], (fx - j0)[..., None]
    f00, f01 = field[i0, j0], field[i0, j0 + 1]
    f10, f11 = field[i0 + 1, j0], field[i0 + 1, j0 + 1]
    return (f00 * (1 - tx) + f01 * tx) * (1 - ty) + (f10 * (1 - tx) + f11 * tx) * ty


def plate_to_pinhole(rays: np.ndarray, target: Pinhole) -> np.ndarray:
    """(H,W,2): the target-pinhole pixel coordinates of every plate pixel centre's ray (NaN
    where it has none or it points away)."""
    return target.project(np.asarray(rays, np.float64))


def invert(forward: np.ndarray, target: Pinhole, iterations: int = 60,
           tol_px: float = 1e-4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plate coordinates (Ht,Wt,2) of each target pixel centre, a mask of where the inverse
    exists (inside the plate, every cell corner with a ray, converged) and one of where Newton
    converged at all (also just outside the plate, by linear extrapolation): Newton steps on
    the bilinear plate → target map."""
    h, w = forward.shape[:2]
    tu, tv = np.meshgrid(np.arange(target.width) + 0.5, np.arange(target.height) + 0.5)
    goal = np.stack([tu, tv], -1)
    # NaNs (no ray) would poison the interpolation: fill them with a far-away value so that a
    # Newton step never settles there (such pixels fail the final checks).
    filled = np.where(np.isfinite(forward), forward, -1e6)
    # Start from the target pixel moved by the offset between the two frames at the plate's
    # centre (the fitted pinhole is the plate's first-order model; overscan shifts it).
    c = forward[h // 2, w // 2]
    offset = c - (w // 2 + 0.5, h // 2 + 0.5) if np.isfinite(c).all() else np.zeros(2)
    s = goal - offset
    s[..., 0] = np.clip(s[..., 0], 0.5, w - 0.5)
    s[..., 1] = np.clip(s[..., 1], 0.5, h - 0.5)
    eps = 0.25
    for _ in range(iterations):
        p = _bilinear(filled, s[..., 0], s[..., 1])
        px = _bilinear(filled, s[..., 0] + eps, s[..., 1])
        py = _bilinear(filled, s[..., 0], s[..., 1] + eps)
        j = np.stack([(px - p) / eps, (py - p) / eps], -1)       # (…, 2 [d/dx, d/dy], 2 [u, v])
        a, b = j[..., 0, 0], j[..., 1, 0]
        c, d = j[..., 0, 1], j[..., 1, 1]
        det = a * d - b * c
        r = goal - p
        with np.errstate(invalid="ignore", divide="ignore"):
            dx = (d * r[..., 0] - b * r[..., 1]) / det
            dy = (-c * r[..., 0] + a * r[..., 1]) / det
        step = np.stack([dx, dy], -1)
        step = np.where(np.isfinite(step), step, 0.0)
        norm = np.linalg.norm(step, axis=-1, keepdims=True)
        step *= np.minimum(1.0, 0.25 * max(w, h) / np.maximum(norm, 1e-12))
        s = s + step
        s[..., 0] = np.clip(s[..., 0], -1.0, w + 1.0)
        s[..., 1] = np.clip(s[..., 1], -1.0, h + 1.0)
        if float(np.max(norm)) < 1e-7:
            break
    p = _bilinear(filled, s[..., 0], s[..., 1])
    err = np.linalg.norm(p - goal, axis=-1)
    inside = (s[..., 0] >= 0) & (s[..., 0] <= w) & (s[..., 1] >= 0) & (s[..., 1] <= h)
    # Every corner of the interpolation cell must have a ray.
    valid = np.isfinite(forward).all(axis=-1)
    i0 = np.clip(np.floor(s[..., 1] - 0.5).astype(np.int64), 0, h - 2)
    j0 = np.clip(np.floor(s[..., 0] - 0.5).astype(np.int64), 0, w - 2)
    cell = valid[i0, j0] & valid[i0 + 1, j0] & valid[i0, j0 + 1] & valid[i0 + 1, j0 + 1]
    converged = err < tol_px
    return s, inside & cell & converged, converged


def stmaps(rays: np.ndarray, target: Pinhole) -> dict[str, np.ndarray]:
    """{"undistort": (Ht,Wt,4), "redistort": (H,W,4)} RGBA float32 in the file's row order
    (bottom row first): R, G = normalised source coordinates (bottom-left origin), A = valid."""
    rays = np.asarray(rays, np.float64)
    h, w = rays.shape[:2]
    forward = plate_to_pinhole(rays, target)
    src, ok, converged = invert(forward, target)
    und = np.zeros((target.height, target.width, 4), np.float32)
    und[..., 0] = src[..., 0] / w
    und[..., 1] = 1.0 - src[..., 1] / h
    und[..., 3] = ok
    # Converged coordinates stay also where alpha is 0 (just off the plate): a filtered lookup
    # at the edge then blends continuous values instead of zeros.
    und[~converged, :2] = 0.0
    red = np.zeros((h, w, 4), np.float32)
    fin = np.isfinite(forward).all(axis=-1)
    inside = fin & (forward[..., 0] >= 0) & (forward[..., 0] <= target.width) \
        & (forward[..., 1] >= 0) & (forward[..., 1] <= target.height)
    red[..., 0] = np.where(fin, forward[..., 0] / target.width, 0.0)
    red[..., 1] = np.where(fin, 1.0 - forward[..., 1] / target.height, 0.0)
    red[..., 3] = inside
    return {"undistort": und[::-1].copy(), "redistort": red[::-1].copy()}


def sample_stmap(stmap_rows_bottom_first: np.ndarray, x: np.ndarray, y: np.ndarray,
                 src_width: int, src_height: int) -> np.ndarray:
    """Where an ST-map sends continuous pixel coordinates (x, y) of its own image (top-left
    origin), in source pixels (top-left origin): the lookup Nuke's STMap does, bilinear."""
    top_first = stmap_rows_bottom_first[::-1]
    st = _bilinear(top_first[..., :2].astype(np.float64), x, y)
    return np.stack([st[..., 0] * src_width, (1.0 - st[..., 1]) * src_height], -1)


def central_pinhole(rays: np.ndarray) -> Pinhole:
    """The pinhole that matches the plate at its optical centre: principal point where the
    optical axis lands, focal length the plate's own scale there (so the undistorted image
    keeps the plate's resolution at the centre), the plate's frame size. For a pinhole plate
    this is that pinhole."""
    rays = np.asarray(rays, np.float64)
    h, w = rays.shape[:2]
    z = np.where(np.isfinite(rays[..., 2]), rays[..., 2], -2.0)
    i, j = np.unravel_index(int(np.argmax(z)), z.shape)
    i = int(np.clip(i, 1, h - 2))
    j = int(np.clip(j, 1, w - 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        a = rays[..., 0] / rays[..., 2]
        b = rays[..., 1] / rays[..., 2]
    fx = 2.0 / (a[i, j + 1] - a[i, j - 1])
    fy = 2.0 / (b[i + 1, j] - b[i - 1, j])
    if not (np.isfinite(fx) and np.isfinite(fy) and fx > 0 and fy > 0):
        raise AddonError("the plate's rays have no usable optical centre for a pinhole")
    # Where (a, b) = (0, 0) lands, to first order from the centre pixel.
    cx = (j + 0.5) - a[i, j] * fx
    cy = (i + 0.5) - b[i, j] * fy
    return Pinhole(float(fx), float(fy), float(cx), float(cy), w, h)


def target_pinhole(camera_data, rays: np.ndarray) -> Pinhole:
    """The rig camera itself when it is a pinhole, else the pinhole matching the plate at its
    centre (`central_pinhole`)."""
    if getattr(camera_data, "type", None) == "PERSP":
        return pinhole_from_rays(rays)
    return central_pinhole(rays)


