"""Camera sampling for the synthetic set: the paper's groups (pinhole, fisheye, 360°) as Blender
camera settings, plus the official `{"name", "params"}` JSON where an official model describes the
Blender lens exactly.

A camera spec is a plain JSON-able dict (stored in each sample's .json); `apply_camera` turns it
into Blender camera settings. The ground-truth rays never come from these formulas: they are read
back from the render (see render.py). The formulas here only choose parameters and write the
official JSON, which tests check against the rendered rays.
"""
from __future__ import annotations

import math

import numpy as np

GROUPS = ("pinhole", "fisheye", "pano")
FISHEYE_TYPES = ("FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL")
# The paper's evaluation groups for each generator group.
METRIC_GROUP = {"pinhole": "S.FoV", "fisheye": "L.FoV", "pano": "Pano"}
SENSOR_WIDTH_MM = 36.0


def output_size(group: str, width: int, height: int) -> tuple[int, int]:
    """Image size of a sample: panoramas are always 2:1 (full 360°×180° with square pixels)."""
    if group == "pano":
        return width, max(2, width // 2)
    return width, height


def _pinhole(rng: np.random.Generator, width: int, height: int, fov_deg: float | None = None) -> dict:
    hfov = math.radians(rng.uniform(30.0, 120.0))   # drawn anyway: the rest stays what rng makes
    if fov_deg is not None:
        hfov = math.radians(fov_deg)
    lens = 0.5 * SENSOR_WIDTH_MM / math.tan(0.5 * hfov)
    # Principal point up to ±8 % of the image width off centre (Blender shift is a fraction of the
    # larger side).
    shift_x, shift_y = (float(v) for v in rng.uniform(-0.08, 0.08, 2))
    side = max(width, height)
    fx = lens / SENSOR_WIDTH_MM * width
    cx = width / 2 - shift_x * side
    cy = height / 2 + shift_y * side
    return {
        "blender": {"type": "PERSP", "lens": lens, "sensor_width": SENSOR_WIDTH_MM,
                    "sensor_fit": "HORIZONTAL", "shift_x": shift_x, "shift_y": shift_y},
        # Official pixel-centre grid is u = 0.5..W−0.5, i.e. the same continuous coordinates.
        "official": {"name": "Pinhole", "params": [fx, fx, cx, cy]},
        "nominal_hfov_deg": math.degrees(hfov),
    }


def _equidistant(rng: np.random.Generator, width: int, height: int, fov: float) -> dict:
    # Blender's equidistant fisheye spreads `fisheye_fov` over the full frame width AND height, so
    # a non-square frame gets non-square pixels. Render a square frame of side S ≥ max(W, H) and
    # crop the W×H window (render border): square pixels, and the crop offset moves the
    # principal point.
    side = int(round(max(width, height) * rng.uniform(1.0, 1.2)))
    off_x = int(rng.integers(0, side - width + 1))
    off_y = int(rng.integers(0, side - height + 1))
    f = side / fov  # pixels per radian
    cx, cy = side / 2 - off_x, side / 2 - off_y
    official = None
    if fov < math.pi:
        # Fisheye624 without distortion is r = f·θ exactly; its unprojection (ray z = 1) only
        # covers θ < 90°, so it describes the lens exactly only below 180°.
        official = {"name": "Fisheye624", "params": [f, f, cx, cy] + [0.0] * 12}
    return {
        "blender": {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", "fisheye_fov": fov,
                    "frame": [side, side], "crop": [off_x, off_y]},
        "official": official,
    }


def _lens_radius_px(rng: np.random.Generator, width: int, height: int) -> float:
    # Image-circle radius: from a circle that fits the height (circular fisheye) to one a bit wider
    # than the frame (corners cut off).
    return float(rng.uniform(0.5 * height, 0.58 * width))


def _equisolid(rng: np.random.Generator, width: int, height: int, fov: float) -> dict:
    radius_px = _lens_radius_px(rng, width, height)
    radius_mm = radius_px * SENSOR_WIDTH_MM / width
    lens = radius_mm / (2 * math.sin(fov / 4))  # r = 2f·sin(θ/2) at θ = fov/2
    shift_x, shift_y = (float(v) for v in rng.uniform(-0.04, 0.04, 2))
    return {
        "blender": {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", "fisheye_fov": fov,
                    "fisheye_lens": lens, "sensor_width": SENSOR_WIDTH_MM,
                    "sensor_fit": "HORIZONTAL", "shift_x": shift_x, "shift_y": shift_y},
        "official": None,  # no official model is r = 2f·sin(θ/2)
    }


def _polynomial(rng: np.random.Generator, width: int, height: int, fov: float) -> dict:
    # A lens between stereographic-like r ∝ tan(bθ)/b and equisolid-like r ∝ sin(aθ)/a; Blender
    # wants θ(r) as a quartic in sensor millimetres with negated coefficients.
    radius_mm = _lens_radius_px(rng, width, height) * SENSOR_WIDTH_MM / width
    a = float(rng.uniform(0.2, 0.5))
    theta = np.linspace(0.0, fov / 2, 64)
    shape = np.tan(a * theta) / a if rng.random() < 0.5 else np.sin(a * theta) / a
    r = shape / shape[-1] * radius_mm
    coeffs = np.polynomial.polynomial.polyfit(r, theta, 4)
    k = [float(-c) for c in coeffs]
    shift_x, shift_y = (float(v) for v in rng.uniform(-0.04, 0.04, 2))
    blender = {"type": "PANO", "panorama_type": "FISHEYE_LENS_POLYNOMIAL", "fisheye_fov": fov,
               "sensor_width": SENSOR_WIDTH_MM, "sensor_fit": "HORIZONTAL",
               "shift_x": shift_x, "shift_y": shift_y}
    blender.update({f"fisheye_polynomial_k{i}": k[i] for i in range(5)})
    return {"blender": blender, "official": None}


def _pano(width: int, height: int) -> dict:
    # The official Spherical unprojects u (pixel centres 0.5..W−0.5) as
    # λ = (u − (W'−1)/2)/(W'−1)·2·params[6]; Blender's full equirectangular has
    # λ = (u − W/2)/W·2π. They agree exactly for W' = W+1, H' = H+1 and half-FoVs π, π/2, so
    # those are the params written (the demo's [.., W, H, π, π/2] is off by up to one pixel).
    return {
        "blender": {"type": "PANO", "panorama_type": "EQUIRECTANGULAR",
                    "latitude_min": -math.pi / 2, "latitude_max": math.pi / 2,
                    "longitude_min": -math.pi, "longitude_max": math.pi},
        "official": {"name": "Spherical",
                     "params": [1.0, 1.0, 1.0, 1.0, width + 1.0, height + 1.0, math.pi, math.pi / 2]},
    }


def sample_camera(rng: np.random.Generator, group: str, width: int, height: int,
                  lens: str | None = None, fov_deg: float | None = None) -> dict:
    """A random camera of `group` for a W×H image (`lens` forces a fisheye panorama type,
    `fov_deg` the field of view of a fisheye, or the horizontal one of a pinhole)."""
    if group == "pinhole":
        spec = _pinhole(rng, width, height, fov_deg)
    elif group == "fisheye":
        kind = lens or FISHEYE_TYPES[int(rng.integers(len(FISHEYE_TYPES)))]
        fov = math.radians(rng.uniform(120.0, 220.0) if fov_deg is None else fov_deg)
        make = {"FISHEYE_EQUIDISTANT": _equidistant, "FISHEYE_EQUISOLID": _equisolid,
                "FISHEYE_LENS_POLYNOMIAL": _polynomial}[kind]
        spec = make(rng, width, height, fov)
        spec["nominal_fov_deg"] = math.degrees(fov)
    elif group == "pano":
        spec = _pano(width, height)
    else:
        raise ValueError(f"unknown camera group {group!r}")
    spec["group"] = group
    spec["metric_group"] = METRIC_GROUP[group]
    spec["size"] = [width, height]
    return spec


_DEFAULTS = {"shift_x": 0.0, "shift_y": 0.0, "sensor_fit": "HORIZONTAL", "sensor_width": SENSOR_WIDTH_MM,
             "lens": 50.0}


def apply_camera(cam_data, spec: dict) -> None:
    """Set a bpy Camera datablock from `spec["blender"]` (frame/crop are render settings)."""
    b = spec["blender"]
    # One camera datablock serves every sample: reset what a previous lens may have set (a
    # leftover shift moves a panorama's image too).
    for key, value in _DEFAULTS.items():
        setattr(cam_data, key, value)
    cam_data.type = b["type"]
    cam_data.clip_start = 0.01
    cam_data.clip_end = 1.0e4
    for key, value in b.items():
        if key in ("type", "frame", "crop"):
            continue
        setattr(cam_data, key, value)
