"""The plate's lens as one of Blender's motion-tracking distortion models, fitted to the rays.

Blender (libmv) models, in the tracker's pixel frame (origin at the frame's bottom-left corner,
continuous coordinates: the default principal point is (W/2, H/2)), with x = X/Z, y = Y/Z the
undistorted normalised coordinates, r² = x² + y², f the focal length in pixels, c the principal
point, and the distorted pixel d:

* POLYNOMIAL  d = f·x·(1 + k1 r² + k2 r⁴ + k3 r⁶) + c
* DIVISION    d = f·x / (1 + k1 r² + k2 r⁴) + c
* BROWN       d = f·x·(1 + k1 r² + k2 r⁴ + k3 r⁶ + k4 r⁸) + c   (p1 = p2 = 0: a centred lens)
* NUKE        defined the other way round, in coordinates normalised by half the larger image
              side s: with x_d = (d − c)/s, x_u = x_d / (1 + k1 r_d² + k2 r_d⁴), and x = x_u·s/f.

These were checked against Blender's Movie Distortion node (dots through each model, 4.2 and 5.0,
see tests/test_lens_distortion.py). All four are radial, so the top-left pixel frame of our rays
fits the same coefficients; only the principal point's y flips (c_y,blender = H − c_y).

Pure numpy; `camera/movie_clip.py` writes the result into a Movie Clip.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import AddonError
from .least_squares import levenberg_marquardt

MODELS = ("POLYNOMIAL", "DIVISION", "NUKE", "BROWN")
COEFFS = {"POLYNOMIAL": ("k1", "k2", "k3"), "DIVISION": ("division_k1", "division_k2"),
          "NUKE": ("nuke_k1", "nuke_k2"), "BROWN": ("brown_k1", "brown_k2", "brown_k3", "brown_k4")}
# A lens wider than this (off-axis angle of any ray) is beyond every model: they divide by Z.
MAX_OFF_AXIS_DEG = 88.0
SAMPLES = 3000


@dataclass
class LensFit:
    """One model fitted to the plate: pixels in our top-left frame (pixel centre i at i + 0.5)."""
    model: str
    focal_px: float
    cx: float
    cy: float
    coeffs: dict = field(default_factory=dict)
    rms_px: float = float("nan")          # distorted-pixel RMS over the sampled rays
    max_px: float = float("nan")

    def radial(self, r_u: np.ndarray, width: int, height: int) -> np.ndarray:
        """Distorted radius in pixels for undistorted normalised radii r_u (= tan θ)."""
        k = [self.coeffs[c] for c in COEFFS[self.model]]
        f = self.focal_px
        if self.model in ("POLYNOMIAL", "BROWN"):
            r2 = r_u * r_u
            poly = 1.0 + sum(kk * r2 ** (i + 1) for i, kk in enumerate(k))
            return f * r_u * poly
        if self.model == "DIVISION":
            r2 = r_u * r_u
            return f * r_u / (1.0 + k[0] * r2 + k[1] * r2 * r2)
        # NUKE: invert r_u·f/s = r_d/(1 + k1 r_d² + k2 r_d⁴) for r_d (normalised by s) by Newton.
        s = max(width, height) / 2.0
        target = r_u * f / s
        rd = target.copy()
        for _ in range(50):
            den = 1.0 + k[0] * rd ** 2 + k[1] * rd ** 4
            g = rd / den - target
            dg = (den - rd * (2 * k[0] * rd + 4 * k[1] * rd ** 3)) / den ** 2
            rd = rd - g / np.where(np.abs(dg) > 1e-9, dg, 1e-9)
        return rd * s

    def project(self, rays: np.ndarray, width: int, height: int) -> np.ndarray:
        """(…,3) OpenCV rays → distorted plate pixels (…,2), top-left frame."""
        with np.errstate(invalid="ignore", divide="ignore"):
            x = rays[..., 0] / rays[..., 2]
            y = rays[..., 1] / rays[..., 2]
            r = np.hypot(x, y)
            rd = self.radial(r, width, height)
            scale = np.where(r > 1e-12, rd / np.maximum(r, 1e-12), self.focal_px)
        return np.stack([x * scale + self.cx, y * scale + self.cy], -1)

    def summary(self) -> str:
        ks = ", ".join(f"{k}={v:.5g}" for k, v in self.coeffs.items())
        return f"{self.model} (f {self.focal_px:.1f} px, {ks}): RMS {self.rms_px:.3f} px"


def _samples(rays: np.ndarray, n: int = SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    h, w = rays.shape[:2]
    step = max(1, int(math.sqrt(h * w / n)))
    rows = np.arange(step // 2, h, step)
    cols = np.arange(step // 2, w, step)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    r = rays[rr, cc].reshape(-1, 3)
    px = np.stack([cc.reshape(-1) + 0.5, rr.reshape(-1) + 0.5], -1).astype(np.float64)
    ok = np.isfinite(r).all(axis=1)
    return r[ok].astype(np.float64), px[ok]


def check_expressible(rays: np.ndarray) -> None:
    """AddonError when no Blender model can express the lens (≈ 180° or wider, panoramas)."""
    z = rays[..., 2][np.isfinite(rays[..., 2])]
    if not z.size:
        raise AddonError("the plate has no rays")
    widest = math.degrees(math.acos(float(np.clip(z.min(), -1.0, 1.0))))
    if widest >= MAX_OFF_AXIS_DEG:
        raise AddonError(f"the lens reaches {widest:.0f}° off axis ({2 * widest:.0f}° across): none of "
                         "Blender's tracking distortion models (Polynomial, Divisions, Nuke, "
                         "Brown-Conrady) can express it; no Movie Clip lens made")


def fit_model(rays: np.ndarray, model: str, start: tuple[float, float, float] | None = None) -> LensFit:
    """Fit one model (focal length, principal point, coefficients) to (H,W,3) rays."""
    if model not in MODELS:
        raise AddonError(f"unknown distortion model {model!r} (choose from {', '.join(MODELS)})")
    h, w = rays.shape[:2]
    r, px = _samples(rays)
    if start is None:
        from .stmap import central_pinhole
        pin = central_pinhole(rays)
        start = (0.5 * (pin.fx + pin.fy), pin.cx, pin.cy)
    n = len(COEFFS[model])

    def make(p: np.ndarray) -> LensFit:
        return LensFit(model, float(p[0]), float(p[1]), float(p[2]),
                       {c: float(v) for c, v in zip(COEFFS[model], p[3:])})

    def residual(p: np.ndarray) -> np.ndarray:
        d = make(p).project(r, w, h) - px
        d = d.reshape(-1)
        return np.where(np.isfinite(d), d, 1e3)

    p = levenberg_marquardt(residual, np.array([*start, *([0.0] * n)]), iters=60)
    fit = make(p)
    err = np.linalg.norm(fit.project(r, w, h) - px, axis=1)
    err = np.where(np.isfinite(err), err, 1e3)
    fit.rms_px = float(np.sqrt(np.mean(err ** 2)))
    fit.max_px = float(err.max())
    return fit


def fit_lens(rays: np.ndarray, models=MODELS) -> tuple[LensFit, list[LensFit]]:
    """Every model fitted to the rays; (the best by RMS, all of them). AddonError where no model
    can express the lens."""
    rays = np.asarray(rays, np.float64)
    check_expressible(rays)
    fits = [fit_model(rays, m) for m in models]
    return min(fits, key=lambda f: f.rms_px), fits


