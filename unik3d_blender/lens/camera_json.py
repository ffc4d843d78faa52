"""Export a Blender camera (or a `CameraFit`) as the official UniK3D camera JSON.

`{"name": <model>, "params": [...]}` at the render resolution, so a rig can be fed back to the
model as a known camera (`python -m model --camera C.json`, the worker's `camera`):

* PERSP → Pinhole [fx, fy, cx, cy]: exact.
* EQUIRECTANGULAR → Spherical [1, 1, 1, 1, W, H, hFoV/2, vFoV/2]: exact for a panorama centred on
  the view axis (the official model has no longitude/latitude offset); otherwise the error of the
  missing rotation is reported.
* Fisheyes whose rays stay below 90° off-axis → Fisheye624 [fx, fy, cx, cy, k1..k6, 0…]: exact for
  FISHEYE_EQUIDISTANT (k = 0) and, to 1e-9°, FISHEYE_EQUISOLID (k = the Taylor series of
  2·sin(θ/2)); FISHEYE_LENS_POLYNOMIAL by least squares.
* Wider fisheyes (≥ 90°: Fisheye624's unprojection uses tan θ) → MEI [fx, fy, cx, cy, k1, k2, 0, 0, ξ]
  by least squares.
* CENTRAL_CYLINDRICAL has no official counterpart; a CUSTOM rig exports its stored parametric fit.

Pixel centres are at +0.5 on both sides (official `get_rays` and `camera_rays`).
`export_camera_json` also returns the worst angular error of the export over the frame.
"""
from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from ..errors import AddonError
from ..files import write_replacing
from .camera_fit import CameraFit, angles_deg
from .least_squares import levenberg_marquardt
from .rays import camera_props, fit_side, rays_from_props, sensor_mm

# Fisheye624 unprojects with tan θ: stay clear of 90°.
_FISHEYE624_MAX_DEG = 89.0


def _source_props(source: Any, width: int | None, height: int | None) -> tuple[dict, int, int]:
    """(Blender properties, W, H) of a CameraFit, a props dict, a bpy camera or camera object.

    A UniK3D camera (it stores its parametric fit) defaults to the photo's size it was fitted at."""
    if getattr(source, "type", None) == "CAMERA" and hasattr(source, "data"):   # an object
        stored = source.data.get("unik3d_parametric")
        if not stored and not (width and height):
            raise AddonError(f"{source.name!r} is not a UniK3D camera (reconstruct an image with the "
                             "camera output), or give the render width and height")
        if stored:
            w, h = json.loads(stored)["resolution"]
            width, height = width or int(w), height or int(h)
        source = source.data
    elif source is None or (hasattr(source, "bl_rna") and not hasattr(source, "sensor_fit")):
        raise AddonError(f"{getattr(source, 'name', source)!r} is not a UniK3D camera")
    if isinstance(source, CameraFit):
        w, h = source.resolution
        return dict(source.params), int(width or w), int(height or h)
    if isinstance(source, dict):
        props = source
    elif getattr(source, "type", None) == "CUSTOM":
        stored = source.get("unik3d_parametric")
        if not stored:
            raise AddonError(f"camera {source.name!r} is a CUSTOM camera without a stored parametric "
                             "fit; the official camera JSON needs a parametric model")
        fit = CameraFit.from_dict(json.loads(stored))
        w, h = fit.resolution
        return dict(fit.params), int(width or w), int(height or h)
    else:
        props = camera_props(source)
    if not width or not height:
        raise AddonError("camera JSON export: give the render width and height")
    return dict(props), int(width), int(height)


def _theta_samples(props: dict, w: int, h: int) -> np.ndarray:
    """Off-axis angles the camera actually renders (for the radial fits), ascending."""
    rays = rays_from_props(props, w, h)
    theta = np.arccos(np.clip(rays[..., 2], -1.0, 1.0))
    theta = theta[np.isfinite(theta)]
    if theta.size == 0:
        raise AddonError("camera JSON export: the camera renders no rays at this resolution")
    return np.linspace(0.0, float(theta.max()), 400)


def _fisheye_radial(props: dict, w: int, h: int) -> tuple[float, float, float, float, Any]:
    """(fx, fy, cx, cy, g) with pixel offset = (fx·g(θ)·cos ψ, fy·g(θ)·sin ψ) for this fisheye."""
    ptype = props["panorama_type"]
    sx, sy = float(props.get("shift_x", 0.0)), float(props.get("shift_y", 0.0))
    cx, cy = w * (0.5 - sx), h * (0.5 + sy)
    if ptype == "FISHEYE_EQUIDISTANT":
        fov = float(props["fisheye_fov"])
        return w / fov, h / fov, cx, cy, lambda t: t
    sw, sh = sensor_mm(props, w, h)
    px_per_mm = w / sw
    if ptype == "FISHEYE_EQUISOLID":
        lens = float(props["fisheye_lens"])
        f = lens * px_per_mm
        return f, f, cx, cy, lambda t: 2.0 * np.sin(t / 2.0)
    # Polynomial θ(r_mm): invert on a dense grid (monotone over the used range).
    k = [float(props[f"fisheye_polynomial_k{i}"]) for i in range(5)]
    r_max = 0.5 * math.hypot(sw, sh) * 1.5
    r = np.linspace(0.0, r_max, 4000)
    theta = -(k[0] + r * (k[1] + r * (k[2] + r * (k[3] + r * k[4]))))
    mono = np.maximum.accumulate(theta)
    keep = np.concatenate([[True], np.diff(mono) > 0])
    t_grid, r_grid = mono[keep], r[keep]
    return px_per_mm, px_per_mm, cx, cy, lambda t: np.interp(t, t_grid, r_grid)


def _angle_error_deg(model_r: np.ndarray, target_r: np.ndarray, theta: np.ndarray) -> float:
    """Worst angular error of a radial mapping: radius error over the local slope dr/dθ."""
    slope = np.gradient(target_r, theta)
    slope = np.where(np.abs(slope) > 1e-12, slope, 1e-12)
    return float(np.degrees(np.max(np.abs(model_r - target_r) / np.abs(slope))))


# Taylor series of 2·sin(θ/2) = θ + Σ c_n θ^(2n+1), n = 1..6
_EQUISOLID_K = [(-1) ** n / (4 ** n * math.factorial(2 * n + 1)) for n in range(1, 7)]


def _fisheye624(props: dict, w: int, h: int) -> tuple[dict, float]:
    fx, fy, cx, cy, g = _fisheye_radial(props, w, h)
    theta = _theta_samples(props, w, h)
    ptype = props["panorama_type"]
    if ptype == "FISHEYE_EQUIDISTANT":
        scale, k = 1.0, [0.0] * 6
    elif ptype == "FISHEYE_EQUISOLID":
        scale, k = 1.0, list(_EQUISOLID_K)
    else:
        # g(θ) ≈ s·(θ + Σ kᵢθ^(2i+1)): linear least squares in (s, s·k₁ … s·k₆).
        a = np.stack([theta ** (2 * i + 1) for i in range(7)], axis=1)
        sol = np.linalg.lstsq(a, g(theta), rcond=None)[0]
        scale = float(sol[0])
        k = [float(c / scale) for c in sol[1:]]
    model = scale * (theta + sum(ki * theta ** (2 * i + 3) for i, ki in enumerate(k)))
    err = _angle_error_deg(model, g(theta), theta)
    params = [fx * scale, fy * scale, cx, cy, *k, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return {"name": "Fisheye624", "params": params}, err


def _mei(props: dict, w: int, h: int) -> tuple[dict, float]:
    fx, fy, cx, cy, g = _fisheye_radial(props, w, h)
    theta = _theta_samples(props, w, h)
    target = g(theta)

    def radius(p: np.ndarray) -> np.ndarray:
        s, xi, k1, k2 = p
        rho = np.sin(theta) / (np.cos(theta) + xi)
        return s * rho * (1.0 + k1 * rho ** 2 + k2 * rho ** 4)

    # Start from the unit sphere with ξ = 1 (stereographic), scaled to match the slope at 0.
    p = levenberg_marquardt(lambda q: radius(q) - target, np.array([2.0, 1.0, 0.0, 0.0]), np.ones(4), iters=100)
    err = _angle_error_deg(radius(p), target, theta)
    s, xi, k1, k2 = (float(x) for x in p)
    return {"name": "MEI", "params": [fx * s, fy * s, cx, cy, k1, k2, 0.0, 0.0, xi]}, err


def _linear_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(slope a, zero crossing x0) of the least-squares line y = a·(x − x0)."""
    a, b = np.polyfit(x, y, 1)
    return float(a), float(-b / a) if a != 0 else float("nan")


def _spherical(props: dict, w: int, h: int) -> tuple[dict, float]:
    # The official Spherical puts longitude 0 at u = (W'−1)/2 and spaces pixel centres by
    # FoV/(W'−1) (the same for latitude with y = +sin lat), with no other centre parameter. Read
    # slope and zero crossing off Blender's own rays, so the export is exact for any centred range:
    # a symmetric Blender range gives W' = W + 1 and the full FoV.
    rays = rays_from_props(props, w, h)
    u = np.arange(w) + 0.5
    v = np.arange(h) + 0.5
    mid = rays[h // 2]
    lon = np.unwrap(np.arctan2(mid[:, 0], mid[:, 2]))
    col = rays[:, w // 2]
    lat = np.arcsin(np.clip(col[:, 1] / np.linalg.norm(col, axis=-1), -1.0, 1.0))
    a, u0 = _linear_fit(u, lon)
    b, v0 = _linear_fit(v, lat)
    if not (a > 0 and b > 0 and np.isfinite(u0) and np.isfinite(v0)):
        raise AddonError("camera JSON export: a mirrored equirectangular camera (longitude or "
                         "latitude range reversed) has no official Spherical model")
    wp, hp = 2.0 * u0 + 1.0, 2.0 * v0 + 1.0
    # Whole pixel counts when they are (the usual case), so the JSON reads as a panorama size.
    wp, hp = (float(round(x)) if abs(x - round(x)) < 1e-6 * max(1.0, x) else x for x in (wp, hp))
    hfov, vfov = a * (wp - 1.0), b * (hp - 1.0)
    cam = {"name": "Spherical", "params": [1.0, 1.0, 1.0, 1.0, wp, hp, hfov / 2, vfov / 2]}
    # Error: compare with the official unprojection (lon = (u − (W'−1)/2)/(W'−1)·hFoV, y = +sin lat).
    uu, vv = np.meshgrid(u, v)
    lon = (uu - (wp - 1) / 2) / (wp - 1) * hfov
    lat = (vv - (hp - 1) / 2) / (hp - 1) * vfov
    official = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    err = float(angles_deg(official, rays).max())
    return cam, err


def export_camera_json(source: Any, width: int | None = None,
                       height: int | None = None) -> tuple[dict, float]:
    """(official camera JSON dict, worst angular error of the export in degrees)."""
    props, w, h = _source_props(source, width, height)
    ctype = props.get("type")
    if ctype == "PERSP":
        horizontal, size = fit_side(props, w, h)
        side = w if horizontal else h
        f = float(props["lens"]) * side / size
        cx = w / 2.0 - float(props.get("shift_x", 0.0)) * side
        cy = h / 2.0 + float(props.get("shift_y", 0.0)) * side
        return {"name": "Pinhole", "params": [f, f, cx, cy]}, 0.0
    if ctype != "PANO":
        raise AddonError(f"camera JSON export: camera type {ctype!r} has no official model")
    ptype = props.get("panorama_type")
    if ptype == "EQUIRECTANGULAR":
        return _spherical(props, w, h)
    if ptype in ("FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL"):
        theta_max = math.degrees(float(_theta_samples(props, w, h)[-1]))
        if theta_max < _FISHEYE624_MAX_DEG:
            return _fisheye624(props, w, h)
        return _mei(props, w, h)
    raise AddonError(f"camera JSON export: panorama type {ptype} has no official UniK3D camera "
                     "model (Pinhole, Spherical, Fisheye624 or MEI); use the ray map instead")


def camera_json(source: Any, width: int | None = None, height: int | None = None) -> dict:
    """The official `{"name", "params"}` camera for a CameraFit or Blender camera."""
    return export_camera_json(source, width, height)[0]


def write_camera_json(source: Any, path: str | os.PathLike, width: int | None = None,
                      height: int | None = None) -> float:
    """Write `source` (a UniK3D camera object, a CameraFit, a Blender camera or its properties;
    `width`/`height` the render size, default: the size a UniK3D camera was fitted at) as the
    official `{"name", "params"}` JSON, atomically (a temporary name renamed at the end). Returns
    the export's worst angular error in degrees."""
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if os.path.isdir(path):
        raise AddonError(f"{path}: the camera JSON target is a directory")
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} does not exist")
    cam, err = export_camera_json(source, width, height)

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(cam, fh, indent=1)
            fh.write("\n")

    write_replacing(path, write, "the camera JSON")
    return err
