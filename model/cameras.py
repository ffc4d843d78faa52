"""The official UniK3D camera models, re-implemented in torch.

Each camera holds a 1-D float32 `params` tensor in the official layout and offers `project`,
`unproject`, `get_rays`, `crop`, `resize` and JSON in/out. The formulas follow the official
`unik3d/utils/camera.py` exactly (tangential and thin-prism terms computed on the radially
distorted point, the same Newton / trust-region iteration counts, thresholds and clamps), so the
rays that condition the network match the official ones. Three deliberate differences:

* `crop` and `resize` return a new camera; the official ones mutate the caller's camera (and
  `infer` therefore changes the user's camera in place).
* The 15-parameter single-focal OPENCV / Fisheye624 layout `[f, cx, cy, k1..k6, p1, p2, s1..s4]`
  is converted to the 16-parameter layout on construction. (The official code reads the
  distortion coefficients of the 15-parameter layout at the 16-parameter offsets, i.e. shifted by
  one, which cannot be what anyone means.)
* With thin-prism but no tangential coefficients, the official Newton Jacobian starts from a
  matrix of ones instead of the identity (its off-diagonal entries are then ~1 and the iteration
  diverges); we start from the identity, so such cameras unproject correctly.

Shapes: `project` takes (..., 3) points and returns (..., 2) pixels; `unproject` takes (..., 2)
pixels and returns (..., 3) rays (not normalised, as the official ones); `get_rays(H, W)` returns
the normalised (3, H, W) ray map of the pixel-centre grid.
"""
from __future__ import annotations

import json
import math
import numbers
from pathlib import Path
from typing import Any, ClassVar, Sequence

import torch

from .errors import UniK3DError

__all__ = [
    "Camera", "Pinhole", "OPENCV", "Fisheye624", "MEI", "EUCM", "Spherical",
    "CAMERA_CLASSES", "camera_from_json", "load_camera_json", "pixel_grid",
]


def pixel_grid(height: int, width: int, device: torch.device | str | None = None) -> torch.Tensor:
    """(H, W, 2) pixel-centre coordinates u = 0.5..W-0.5, v = 0.5..H-0.5 (float32)."""
    u = torch.linspace(0.5, width - 0.5, width, device=device, dtype=torch.float32)
    v = torch.linspace(0.5, height - 0.5, height, device=device, dtype=torch.float32)
    return torch.stack([u.expand(height, width), v[:, None].expand(height, width)], dim=-1)


# Focal lengths and principal points beyond this many pixels are no camera (a 2000 mm lens on
# 2 µm pixels is 1e6 px); they only make every ray the optical axis.
MAX_PIXELS = 1e6


class Camera:
    """Base class: `params[0:4]` = fx, fy, cx, cy (dummies for Spherical)."""

    name: ClassVar[str] = "Camera"
    num_params: ClassVar[int] = 4

    def __init__(self, params: torch.Tensor | Sequence[float]) -> None:
        # Always a private copy: the official classes share the caller's tensor and mutate it.
        p = torch.as_tensor(params, dtype=torch.float32).detach().clone()
        if p.ndim != 1:
            raise UniK3DError(f"{self.name} camera: params must be a flat list, got shape {tuple(p.shape)}")
        p = self._normalise_layout(p)
        if p.numel() != self.num_params:
            raise UniK3DError(
                f"{self.name} camera: expected {self.num_params} params "
                f"({', '.join(self.param_names())}), got {p.numel()}")
        if not bool(torch.isfinite(p).all()):
            raise UniK3DError(f"{self.name} camera: params must be finite numbers, got {p.tolist()}")
        self._validate(p)
        self.params = p

    # -- layout and validation -------------------------------------------------------------
    @classmethod
    def param_names(cls) -> list[str]:
        return ["fx", "fy", "cx", "cy"]

    def _normalise_layout(self, p: torch.Tensor) -> torch.Tensor:
        return p

    def _validate(self, p: torch.Tensor) -> None:
        if not (p[0] > 0 and p[1] > 0):
            raise UniK3DError(f"{self.name} camera: focal lengths fx, fy must be positive, got "
                              f"{p[0].item():g}, {p[1].item():g}")
        if max(abs(float(v)) for v in p[:4]) > MAX_PIXELS:
            raise UniK3DError(f"{self.name} camera: fx, fy, cx, cy must be within {MAX_PIXELS:g} pixels, "
                              f"got {', '.join(f'{float(v):g}' for v in p[:4])}")

    def _new(self, params: torch.Tensor) -> "Camera":
        cam = object.__new__(type(self))
        cam.params = params
        return cam

    def _p(self, like: torch.Tensor) -> torch.Tensor:
        return self.params.to(device=like.device)

    # -- geometry ------------------------------------------------------------------------
    def project(self, points: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def get_rays(self, height: int, width: int, device: torch.device | str | None = None) -> torch.Tensor:
        """Normalised rays (3, H, W) of the pixel-centre grid (norm clamped at 1e-4, as official)."""
        uv = pixel_grid(height, width, device=device if device is not None else self.params.device)
        rays = self.unproject(uv)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True).clamp(min=1e-4)
        return rays.permute(2, 0, 1).contiguous()

    def crop(self, left: float, top: float, right: float = 0.0, bottom: float = 0.0) -> "Camera":
        """Camera of the image cropped by (left, top, right, bottom) pixels; negative = padding."""
        p = self.params.clone()
        p[2] -= left
        p[3] -= top
        return self._new(p)

    def resize(self, factor: float) -> "Camera":
        """Camera of the image scaled by `factor` (fx, fy, cx, cy scaled)."""
        p = self.params.clone()
        p[:4] *= factor
        return self._new(p)

    def to(self, device: torch.device | str) -> "Camera":
        return self._new(self.params.to(device))

    # -- properties ----------------------------------------------------------------------
    @property
    def hfov(self) -> float:
        """Horizontal FoV in radians, assuming the image spans [0, 2cx] (the official assumption).

        Measured as the sum of the off-axis angles of the rays at (0, cy) and (2cx, cy), which for
        Pinhole equals the official 2·atan(cx/fx) and stays meaningful beyond 180° for fisheyes.
        """
        cx, cy = float(self.params[2]), float(self.params[3])
        return self._span_angle([[0.0, cy], [2.0 * cx, cy]])

    @property
    def vfov(self) -> float:
        cx, cy = float(self.params[2]), float(self.params[3])
        return self._span_angle([[cx, 0.0], [cx, 2.0 * cy]])

    def _span_angle(self, pixels: list[list[float]]) -> float:
        rays = self.unproject(torch.tensor(pixels, dtype=torch.float32)).double()
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True).clamp(min=1e-12)
        return float(torch.arccos(rays[:, 2].clamp(-1.0, 1.0)).sum())

    @property
    def is_perspective(self) -> bool:
        return isinstance(self, Pinhole)

    @property
    def is_spherical(self) -> bool:
        return isinstance(self, Spherical)

    @property
    def is_fisheye(self) -> bool:
        return isinstance(self, Fisheye624)

    # -- JSON ----------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "params": [float(x) for x in self.params.tolist()]}

    def __repr__(self) -> str:
        vals = ", ".join(f"{x:.6g}" for x in self.params.tolist())
        return f"{self.name}([{vals}])"


# ---------------------------------------------------------------------------------------------
class Pinhole(Camera):
    """[fx, fy, cx, cy]."""

    name = "Pinhole"
    num_params = 4

    @classmethod
    def from_K(cls, K: torch.Tensor | Sequence[Sequence[float]]) -> "Pinhole":
        K = torch.as_tensor(K, dtype=torch.float32)
        return cls(torch.stack([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))

    def K(self) -> torch.Tensor:
        fx, fy, cx, cy = self.params.tolist()
        return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)

    def project(self, points: torch.Tensor) -> torch.Tensor:
        p = self._p(points)
        x, y, z = points.to(torch.float32).unbind(-1)
        # K @ X, then divide by z clamped at 0.01 (official).
        zc = z.clamp(min=0.01)
        return torch.stack([(p[0] * x + p[2] * z) / zc, (p[1] * y + p[3] * z) / zc], dim=-1)

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        # The official code multiplies by torch.inverse(K); use the same inverse for fidelity.
        kinv = torch.linalg.inv(self.K().to(uv.device))
        u, v = uv.to(torch.float32).unbind(-1)
        x = kinv[0, 0] * u + kinv[0, 1] * v + kinv[0, 2]
        y = kinv[1, 0] * u + kinv[1, 1] * v + kinv[1, 2]
        z = kinv[2, 0] * u + kinv[2, 1] * v + kinv[2, 2]
        zc = z.clamp(min=1e-4)
        return torch.stack([x / zc, y / zc, z / zc], dim=-1)


# ---------------------------------------------------------------------------------------------
class EUCM(Camera):
    """Enhanced unified camera model [fx, fy, cx, cy, alpha, beta]."""

    name = "EUCM"
    num_params = 6

    @classmethod
    def param_names(cls) -> list[str]:
        return ["fx", "fy", "cx", "cy", "alpha", "beta"]

    def project(self, points: torch.Tensor) -> torch.Tensor:
        fx, fy, cx, cy, alpha, beta = self._p(points).unbind()
        x, y, z = points.to(torch.float32).unbind(-1)
        d = torch.sqrt(beta * (x ** 2 + y ** 2) + z ** 2)
        den = (alpha * d + (1 - alpha) * z).clip(min=1e-3)
        return torch.stack([fx * (x / den) + cx, fy * (y / den) + cy], dim=-1)

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        fx, fy, cx, cy, alpha, beta = self._p(uv).unbind()
        u, v = uv.to(torch.float32).unbind(-1)
        mx = (u - cx) / fx
        my = (v - cy) / fy
        r2 = mx ** 2 + my ** 2
        s = 1 - (2 * alpha - 1) * beta * r2
        mz = (1 - beta * alpha ** 2 * r2) / (alpha * torch.sqrt(s.clip(min=1e-5)) + (1 - alpha))
        coeff = 1 / torch.sqrt(mx ** 2 + my ** 2 + mz ** 2 + 1e-5)
        return torch.stack([coeff * mx, coeff * my, (coeff * mz).clamp(min=1e-3)], dim=-1)


# ---------------------------------------------------------------------------------------------
class Spherical(Camera):
    """Equirectangular [fx, fy, cx, cy (dummies), W, H, hFoV/2, vFoV/2] (radians, halved)."""

    name = "Spherical"
    num_params = 8

    @classmethod
    def param_names(cls) -> list[str]:
        return ["fx", "fy", "cx", "cy", "W", "H", "hfov/2", "vfov/2"]

    @classmethod
    def panorama(cls, width: int, height: int) -> "Spherical":
        """Full 360° x (180°·H/W) panorama, as the official demo writes it."""
        return cls([1.0, 1.0, 1.0, 1.0, float(width), float(height), math.pi, math.pi * height / width])

    def _validate(self, p: torch.Tensor) -> None:
        if not (p[4] > 1 and p[5] > 1):
            raise UniK3DError(f"Spherical camera: W and H (params 5, 6) must be > 1, got "
                              f"{p[4].item():g}, {p[5].item():g}")
        if not (p[6] > 0 and p[7] > 0):
            raise UniK3DError(f"Spherical camera: half-FoVs (params 7, 8) must be positive, got "
                              f"{p[6].item():g}, {p[7].item():g}")

    def project(self, points: torch.Tensor) -> torch.Tensor:
        p = self._p(points)
        w, h, hfov, vfov = p[4], p[5], 2 * p[6], 2 * p[7]
        pts = points.to(torch.float32)
        lon = torch.atan2(pts[..., 0], pts[..., 2])
        lat = torch.asin(pts[..., 1] / torch.linalg.vector_norm(pts, dim=-1).clamp(min=1e-5))
        u = lon / hfov * (w - 1) + (w - 1) / 2
        v = lat / vfov * (h - 1) + (h - 1) / 2
        return torch.stack([u, v], dim=-1)

    def unproject(self, uv: torch.Tensor) -> torch.Tensor:
        p = self._p(uv)
        w, h, hfov, vfov = p[4], p[5], 2 * p[6], 2 * p[7]
        u, v = uv.to(torch.float32).unbind(-1)
        lon = (u - (w - 1) / 2) / (w - 1) * hfov
        lat = (v - (h - 1) / 2) / (h - 1) * vfov
        # y = +sin(lat) here (the angular module's own grid uses -sin).
        rays = torch.stack([torch.cos(lat) * torch.sin(lon), torch.sin(lat),
                            torch.cos(lat) * torch.cos(lon)], dim=-1)
        return rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True).clip(min=1e-5)

    def crop(self, left: float, top: float, right: float = 0.0, bottom: float = 0.0) -> "Spherical":
        """Official rule: the FoVs scale with the size ratio, W/H shrink (grow when padding)."""
        p = self.params.clone()
        p[2] -= left
        p[3] -= top
        w, h = p[4].clone(), p[5].clone()
        ratio_w = (w - left - right) / w
        ratio_h = (h - top - bottom) / h
        p[4] = w - (left + right)
        p[5] = h - (top + bottom)
        p[6] = p[6] * ratio_w
        p[7] = p[7] * ratio_h
        return self._new(p)

    def resize(self, factor: float) -> "Spherical":
        p = self.params.clone()
        p[:6] *= factor  # also W, H (unrounded, as official)
        return self._new(p)

    @property
    def hfov(self) -> float:
        return float(2 * self.params[6])

    @property
    def vfov(self) -> float:
        return float(2 * self.params[7])


# ---------------------------------------------------------------------------------------------
def _tangential_prism(xr: torch.Tensor, yr: torch.Tensor, p0, p1, s=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Add the tangential (and thin-prism) terms computed on the radially distorted point."""
    xr_sq, yr_sq = xr * xr, yr * yr
    rd_sq = xr_sq + yr_sq
    xd = xr + ((2.0 * xr_sq + rd_sq) * p0 + 2.0 * xr * yr * p1)
    yd = yr + ((2.0 * yr_sq + rd_sq) * p1 + 2.0 * xr * yr * p0)
    if s is not None:
        rd_4 = rd_sq * rd_sq
        xd = xd + (s[0] * rd_sq + s[1] * rd_4)
        yd = yd + (s[2] * rd_sq + s[3] * rd_4)
    return xd, yd


def _newton_tangential(xd: torch.Tensor, yd: torch.Tensor, p0, p1, s, use_tangential: bool,
                       use_prism: bool, iters: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Invert the tangential/thin-prism map with `iters` Newton steps (analytic 2x2 inverse)."""
    xr, yr = xd.clone(), yd.clone()
    if not (use_tangential or use_prism):
        return xr, yr
    for _ in range(iters):
        xr_sq, yr_sq = xr * xr, yr * yr
        rd_sq = xr_sq + yr_sq
        ex, ey = xr.clone(), yr.clone()
        one = torch.ones_like(xr)
        a, b, c, d = one, torch.zeros_like(xr), torch.zeros_like(xr), one
        if use_tangential:
            ex = ex + ((2.0 * xr_sq + rd_sq) * p0 + 2.0 * xr * yr * p1)
            ey = ey + ((2.0 * yr_sq + rd_sq) * p1 + 2.0 * xr * yr * p0)
            a = 1.0 + 6.0 * xr * p0 + 2.0 * yr * p1
            off = 2.0 * (xr * p1 + yr * p0)
            b, c = off, off
            d = 1.0 + 6.0 * yr * p1 + 2.0 * xr * p0
        if use_prism:
            rd_4 = rd_sq * rd_sq
            ex = ex + (s[0] * rd_sq + s[1] * rd_4)
            ey = ey + (s[2] * rd_sq + s[3] * rd_4)
            t1 = 2.0 * (s[0] + 2.0 * s[1] * rd_sq)
            t2 = 2.0 * (s[2] + 2.0 * s[3] * rd_sq)
            a, b = a + xr * t1, b + yr * t1
            c, d = c + xr * t2, d + yr * t2
        inv_det = 1.0 / (a * d - b * c)
        ia, ib, ic, id_ = inv_det * d, inv_det * -b, inv_det * -c, inv_det * a
        e, f = xd - ex, yd - ey
        xr = xr + (ia * e + ib * f)
        yr = yr + (ic * e + id_ * f)
    return xr, yr


def _trust_region_radial(norm: torch.Tensor, k: torch.Tensor, iters: int, eps: float = 1e-3) -> torch.Tensor:
    """Solve th·(1 + Σ k_i th^(2i)) = norm for th with the official trust-region Newton.

    Stops early when the largest |residual| over *all* pixels is below eps (official: a global test).
    """
    n = k.numel()
    c = torch.tensor([2.0 * i + 3 for i in range(n)], device=norm.device)

    def radial(th: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        th_sq = th * th
        pw = torch.stack([th_sq ** (i + 1) for i in range(n)], dim=-1)
        val = (1.0 + torch.sum(pw * k, dim=-1)) * th
        return val, pw

    th = norm.clone()
    delta = torch.full_like(norm, 0.1)
    for _ in range(iters):
        th_rad, pw = radial(th)
        dthd = 1.0 + torch.sum(c * k * pw, dim=-1)
        residual = th_rad - norm
        if torch.max(torch.abs(residual)) < eps:
            break
        safe = torch.where(dthd.abs() < eps, torch.full_like(dthd, eps), dthd)
        step = -residual / safe
        predicted = -(residual * step)
        step_norm = step.abs()
        step_scaled = torch.where(step_norm > delta, step * (delta / step_norm), step)
        th_new = th + step_scaled
        th_rad_new, _ = radial(th_new)
        actual = residual.abs() - (th_rad_new - norm).abs()
        rho = actual / predicted
        rho = torch.where((actual == 0) & (predicted == 0), torch.ones_like(rho), rho)
        delta = torch.where(rho > 0.5, torch.minimum(2.0 * delta, torch.ones_like(delta)), delta)
        delta = torch.where(rho < 0.2, 0.25 * delta, delta)
        th = torch.where(rho > 0.1, th_new, th)
    return th


class _RadTanPrism(Camera):
    """Shared code of OPENCV and Fisheye624: [fx, fy, cx, cy, k1..k6, p1, p2, s1..s4]."""

    num_params = 16

    @classmethod
    def param_names(cls) -> list[str]:
        return ["fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4", "k5", "k6",
                "p1", "p2", "s1", "s2", "s3", "s4"]

    def _normalise_layout(self, p: torch.Tensor) -> torch.Tensor:
        if p.numel() == 15:  # [f, cx, cy, k1..k6, p1, p2, s1..s4]
            return torch.cat([p[:1], p[:1], p[1:]])
        return p

    def _flags(self) -> tuple[bool, bool, bool]:
        p = self.params
        return (bool(p[4:10].abs().sum() > 1e-6), bool(p[10:12].abs().sum() > 1e-6),
                bool(p[12:].abs().sum() > 1e-6))

    def _radial_project(self, ab: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _ray_scale(self, th: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    _num_radial: ClassVar[int] = 6

    def project(self, points: torch.Tensor) -> torch.Tensor:
        p = self._p(points)
        pts = points.to(torch.float32)
        eps = 1e-9
        z = pts[..., 2:3]
        z = torch.where(z.abs() < eps, eps * torch.sign(z), z)
        ab = pts[..., :2] / z
        xr_yr = self._radial_project(ab, p)
        xd, yd = _tangential_prism(xr_yr[..., 0], xr_yr[..., 1], p[10], p[11], p[12:16])
        return torch.stack([xd * p[0] + p[2], yd * p[1] + p[3]], dim=-1)

    def unproject(self, uv: torch.Tensor, max_iters: int = 10) -> torch.Tensor:
        p = self._p(uv)
        uv = uv.to(torch.float32)
        use_radial, use_tan, use_prism = self._flags()
        xd = (uv[..., 0] - p[2]) / p[0]
        yd = (uv[..., 1] - p[3]) / p[1]
        xr, yr = _newton_tangential(xd, yd, p[10], p[11], p[12:16], use_tan, use_prism, max_iters)
        xr_yr = torch.stack([xr, yr], dim=-1)
        norm = torch.linalg.vector_norm(xr_yr, dim=-1)
        k = p[4:4 + self._num_radial]
        th = _trust_region_radial(norm, k, max_iters if use_radial else 0)
        eps = 1e-3
        close = (th.abs() < eps) & (norm.abs() < eps)
        ray_dir = torch.where(close[..., None], xr_yr, (self._ray_scale(th) / norm)[..., None] * xr_yr)
        return torch.cat([ray_dir, torch.ones_like(ray_dir[..., :1])], dim=-1)


class OPENCV(_RadTanPrism):
    """OpenCV rational/tangential/thin-prism model without the rational part (k4..k6 = 0)."""

    name = "OPENCV"
    _num_radial = 3

    def _validate(self, p: torch.Tensor) -> None:
        super()._validate(p)
        if bool(p[7:10].abs().sum() != 0):
            raise UniK3DError(f"OPENCV camera: k4, k5, k6 (params 8-10) must be 0 (the rational model "
                              f"is not supported), got {p[7:10].tolist()}")

    def _radial_project(self, ab: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        r = torch.linalg.vector_norm(ab, dim=-1, keepdim=True)
        pw = torch.cat([torch.pow(r, 2 + 2 * i) for i in range(3)], dim=-1)
        num = 1 + torch.sum(pw * p[4:7], dim=-1, keepdim=True)
        den = 1 + torch.sum(pw * p[7:10], dim=-1, keepdim=True)
        return ab * num / den

    def _ray_scale(self, th: torch.Tensor) -> torch.Tensor:
        return th


class Fisheye624(_RadTanPrism):
    """Project Aria FisheyeRadTanThinPrism: θ_d = θ + Σ k_i θ^(2i+1), then tangential/prism."""

    name = "Fisheye624"
    _num_radial = 6

    def _radial_project(self, ab: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        eps = 1e-9
        r = torch.linalg.vector_norm(ab, dim=-1, keepdim=True)
        th = torch.atan(r)
        th_divr = torch.where(r < eps, torch.ones_like(ab), ab / r)
        pw = torch.cat([torch.pow(th, 3 + 2 * i) for i in range(6)], dim=-1)
        th_k = th + torch.sum(pw * p[4:10], dim=-1, keepdim=True)
        return th_k * th_divr

    def _ray_scale(self, th: torch.Tensor) -> torch.Tensor:
        return torch.tan(th)


# ---------------------------------------------------------------------------------------------
class MEI(Camera):
    """Unified (Mei) model [fx, fy, cx, cy, k1, k2, p1, p2, xi]."""

    name = "MEI"
    num_params = 9

    @classmethod
    def param_names(cls) -> list[str]:
        return ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "xi"]

    def project(self, points: torch.Tensor) -> torch.Tensor:
        p = self._p(points)
        k1, k2, p0, p1, xi = p[4:9].unbind()
        pts = points.to(torch.float32)
        norm = torch.linalg.vector_norm(pts, dim=-1, keepdim=True)
        ab = pts[..., :2] / (pts[..., 2:3] + xi * norm)
        r = torch.linalg.vector_norm(ab, dim=-1, keepdim=True)
        xr_yr = ab * (1 + k1 * r ** 2 + k2 * r ** 4)
        xd, yd = _tangential_prism(xr_yr[..., 0], xr_yr[..., 1], p0, p1)
        return torch.stack([xd * p[0] + p[2], yd * p[1] + p[3]], dim=-1)

    def unproject(self, uv: torch.Tensor, max_iters: int = 20) -> torch.Tensor:
        p = self._p(uv)
        k1, k2, p0, p1, xi = p[4:9].unbind()
        uv = uv.to(torch.float32)
        eps = 1e-6
        use_radial = bool(p[4:6].abs().sum() > 1e-6)
        use_tan = bool(p[6:8].abs().sum() > 1e-6)
        xd = (uv[..., 0] - p[2]) / p[0]
        yd = (uv[..., 1] - p[3]) / p[1]
        xr, yr = _newton_tangential(xd, yd, p0, p1, None, use_tan, False, max_iters)
        xr_yr = torch.stack([xr, yr], dim=-1)
        norm = torch.linalg.vector_norm(xr_yr, dim=-1)
        th = norm.clone()
        for _ in range(max_iters if use_radial else 0):
            th_radial = (1.0 + k1 * torch.pow(th, 2) + k2 * torch.pow(th, 4)) * th
            dthd = 1.0 + 3.0 * k1 * torch.pow(th, 2) + 5.0 * k2 * torch.pow(th, 4)
            step = (norm - th_radial) / dthd
            step = torch.where(dthd.abs() > eps, step, torch.sign(step) * eps * 10.0)
            th = th + step
        close = (th.abs() < eps) & (norm.abs() < eps)
        ray_dir = torch.where(close[..., None], xr_yr, th[..., None] * xr_yr / norm[..., None])
        rho2 = torch.linalg.vector_norm(ray_dir, dim=-1, keepdim=True) ** 2
        sqrt_term = torch.sqrt(1.0 + (1.0 - xi * xi) * rho2)
        pz = 1.0 - xi * (rho2 + 1.0) / (xi + sqrt_term)
        if bool(xi == 1.0):
            pz = (1.0 - rho2) / 2.0
        ray = torch.cat([ray_dir, pz], dim=-1)
        return torch.where(ray.isnan().any(dim=-1, keepdim=True), torch.zeros_like(ray), ray)


# ---------------------------------------------------------------------------------------------
CAMERA_CLASSES: dict[str, type[Camera]] = {
    c.name: c for c in (Pinhole, OPENCV, Fisheye624, MEI, EUCM, Spherical)
}


def camera_from_json(d: Any) -> Camera:
    """Build a camera from the official `{"name": ..., "params": [...]}` format (or a Camera)."""
    if isinstance(d, Camera):
        return d
    if not isinstance(d, dict):
        raise UniK3DError(f"camera: expected an object {{\"name\", \"params\"}}, got {type(d).__name__}")
    name = d.get("name")
    if not isinstance(name, str):
        raise UniK3DError(f"camera: \"name\" must be one of {', '.join(CAMERA_CLASSES)}, got {name!r}")
    cls = CAMERA_CLASSES.get(name) or {k.lower(): v for k, v in CAMERA_CLASSES.items()}.get(name.lower())
    if cls is None:
        raise UniK3DError(f"camera: unknown model {name!r}; expected one of {', '.join(CAMERA_CLASSES)}")
    params = d.get("params")
    if isinstance(params, torch.Tensor) and params.ndim == 1:
        params = params.tolist()
    elif hasattr(params, "tolist") and getattr(params, "ndim", None) == 1:  # numpy array
        params = params.tolist()
    if not isinstance(params, (list, tuple)) or not all(
            isinstance(x, numbers.Real) and not isinstance(x, bool) for x in params):
        raise UniK3DError(f"{cls.name} camera: \"params\" must be a list of numbers, got {params!r}"[:200])
    if not all(math.isfinite(float(x)) for x in params):
        raise UniK3DError(f"{cls.name} camera: params must be finite numbers, got {list(params)}")
    if cls in (OPENCV, Fisheye624) and len(params) not in (15, 16):
        raise UniK3DError(f"{cls.name} camera: expected 16 params ({', '.join(cls.param_names())}) "
                          f"or 15 with a single focal length, got {len(params)}")
    return cls([float(x) for x in params])


def load_camera_json(path: str | Path) -> Camera:
    """Read an official camera JSON file; every failure is one UniK3DError line naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UniK3DError(f"{path}: camera file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UniK3DError(f"{path}: cannot read camera file ({exc.__class__.__name__})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UniK3DError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    try:
        return camera_from_json(data)
    except UniK3DError as exc:
        raise UniK3DError(f"{path}: {exc}") from None
