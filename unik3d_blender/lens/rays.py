"""Blender camera → per-pixel ray field (OpenCV frame), exactly as Cycles renders it.

The formulas follow Cycles (`intern/cycles/blender/camera.cpp`, `kernel/camera/projection.h`,
checked against bpy 5.0.1 by rendering in tests/test_camera_render.py):

* Raster → normalised device coordinates (ndc): pixel centres, ndc_x = (col + 0.5)/W left→right,
  ndc_y = 1 − (row + 0.5)/H, i.e. up (image row 0 is the top).
* PERSP: the sensor spans the "fit" side (width for HORIZONTAL or AUTO with W > H, height
  otherwise; AUTO always uses `sensor_width`, VERTICAL `sensor_height`); focal length in pixels
  f = lens · F / sensor with F the fitted side in pixels; shift_x/y are fractions of F:
  cx = W/2 − shift_x·F, cy = H/2 + shift_y·F.
* PANO and CUSTOM: the viewplane is [0,1]² moved by (shift_x, shift_y), i.e. shift is a fraction
  of *each* side: u = ndc_x + shift_x, v = ndc_y + shift_y. Cycles' panorama space is
  x forward, y left, z up, which is OpenCV (−y, −z, x).
* FISHEYE_EQUISOLID and FISHEYE_LENS_POLYNOMIAL measure the sensor in mm (width × height from the
  sensor fit and the render aspect); FISHEYE_EQUIDISTANT stretches its FoV over width and height.

The ray maths imports numpy and nothing of this package but `errors`, and reads a camera
through plain attribute access (a camera datablock or a dict of its properties), so it works
(and is tested) without Blender. `camera.rays.camera_rays` is the Blender-side entry that also
reads a CUSTOM rig camera's ray map. The Cycles render that checks these rays is a test helper
(synth/ray_render.py).
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..errors import AddonError

# The Blender properties that decide a camera's rays, per camera/panorama type.
COMMON_PROPS = ("type", "sensor_fit", "sensor_width", "sensor_height", "shift_x", "shift_y")
PANO_PROPS = {
    "FISHEYE_EQUIDISTANT": ("fisheye_fov",),
    "FISHEYE_EQUISOLID": ("fisheye_fov", "fisheye_lens"),
    "FISHEYE_LENS_POLYNOMIAL": ("fisheye_fov", "fisheye_polynomial_k0", "fisheye_polynomial_k1",
                                "fisheye_polynomial_k2", "fisheye_polynomial_k3",
                                "fisheye_polynomial_k4"),
    "EQUIRECTANGULAR": ("latitude_min", "latitude_max", "longitude_min", "longitude_max"),
    "CENTRAL_CYLINDRICAL": ("central_cylindrical_range_u_min", "central_cylindrical_range_u_max",
                            "central_cylindrical_range_v_min", "central_cylindrical_range_v_max",
                            "central_cylindrical_radius"),
    "MIRRORBALL": (),
    "EQUIANGULAR_CUBEMAP_FACE": (),
}


def camera_props(camera_data: Any) -> dict[str, Any]:
    """The ray-relevant properties of a `bpy.types.Camera` as a plain dict (Blender names)."""
    props: dict[str, Any] = {name: getattr(camera_data, name) for name in COMMON_PROPS}
    if props["type"] == "PERSP":
        props["lens"] = camera_data.lens
    elif props["type"] == "PANO":
        props["panorama_type"] = camera_data.panorama_type
        for name in PANO_PROPS.get(props["panorama_type"], ()):
            props[name] = getattr(camera_data, name)
    elif props["type"] == "CUSTOM":
        pass
    else:
        raise AddonError(f"camera {getattr(camera_data, 'name', '?')!r}: type {props['type']} has "
                         "no single centre of projection (only PERSP, PANO and CUSTOM have rays)")
    return props


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (u = col + 0.5, v = row + 0.5), each (H, W) float64.

    (height, width), the order of `model.cameras.pixel_grid`."""
    u = np.arange(width, dtype=np.float64) + 0.5
    v = np.arange(height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    return uu, vv


def fit_side(props: Mapping[str, Any], width: int, height: int) -> tuple[bool, float]:
    """(horizontal?, sensor size in mm) as Cycles' sensor fitting decides them."""
    fit = props.get("sensor_fit", "AUTO")
    if fit == "AUTO":
        return width > height, float(props["sensor_width"])
    if fit == "HORIZONTAL":
        return True, float(props["sensor_width"])
    if fit == "VERTICAL":
        return False, float(props["sensor_height"])
    raise AddonError(f"camera sensor_fit {fit!r} is not AUTO, HORIZONTAL or VERTICAL")


def sensor_mm(props: Mapping[str, Any], width: int, height: int) -> tuple[float, float]:
    """Sensor width and height in mm as the fisheye kernels see them (aspect from the render)."""
    horizontal, size = fit_side(props, width, height)
    if horizontal:
        return size, size * height / width
    return size * width / height, size


def _normalise(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    out = np.stack([x, y, z], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return out


def rays_from_props(props: Mapping[str, Any], width: int, height: int,
                    u: np.ndarray | None = None, v: np.ndarray | None = None,
                    clip: bool = True) -> np.ndarray:
    """Unit rays (OpenCV frame) of the camera `props` at pixel positions (u, v).

    `u`, `v` are pixel coordinates with pixel centres at +0.5 (default: the full pixel-centre grid).
    Returns `u.shape + (3,)` float64 with NaN where Cycles renders no ray (outside a fisheye
    circle); `clip=False` extrapolates the formulas there instead (used while fitting).
    """
    if u is None or v is None:
        u, v = pixel_grid(height, width)
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    ctype = props.get("type", "PERSP")
    shift_x = float(props.get("shift_x", 0.0))
    shift_y = float(props.get("shift_y", 0.0))

    if ctype == "PERSP":
        horizontal, size = fit_side(props, width, height)
        side = width if horizontal else height
        f = float(props["lens"]) * side / size
        cx = width / 2.0 - shift_x * side
        cy = height / 2.0 + shift_y * side
        return _normalise((u - cx) / f, (v - cy) / f, np.ones_like(u))
    if ctype != "PANO":
        raise AddonError(f"camera type {ctype!r} has no parametric rays (PERSP or PANO expected)")

    # Panorama viewplane: [0,1]² moved by the shift (a fraction of each side).
    pu = u / width + shift_x
    pv = 1.0 - v / height + shift_y
    ptype = props.get("panorama_type")
    if ptype in ("FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "FISHEYE_LENS_POLYNOMIAL"):
        fov = float(props["fisheye_fov"])
        if ptype == "FISHEYE_EQUIDISTANT":
            a = (pu - 0.5) * 2.0
            b = (pv - 0.5) * 2.0
            r = np.hypot(a, b)
            theta = r * fov * 0.5
            outside = r > 1.0
        else:
            sw, sh = sensor_mm(props, width, height)
            a = (pu - 0.5) * sw
            b = (pv - 0.5) * sh
            r = np.hypot(a, b)
            if ptype == "FISHEYE_EQUISOLID":
                lens = float(props["fisheye_lens"])
                rmax = 2.0 * lens * math.sin(fov * 0.25)
                s = r / (2.0 * lens)
                outside = (r > rmax) | (s > 1.0)
                theta = 2.0 * np.arcsin(np.clip(s, 0.0, 1.0))
            else:
                k = [float(props[f"fisheye_polynomial_k{i}"]) for i in range(5)]
                theta = -(k[0] + r * (k[1] + r * (k[2] + r * (k[3] + r * k[4]))))
                outside = np.abs(theta) > 0.5 * fov
        with np.errstate(invalid="ignore", divide="ignore"):
            cos_phi = np.where(r > 0, a / np.where(r > 0, r, 1.0), 1.0)
            sin_phi = np.where(r > 0, b / np.where(r > 0, r, 1.0), 0.0)
        st = np.sin(theta)
        # Panorama space (cos θ, −cos φ sin θ, sin φ sin θ) → OpenCV (−y, −z, x).
        out = np.stack([cos_phi * st, -sin_phi * st, np.cos(theta)], axis=-1)
    elif ptype == "EQUIRECTANGULAR":
        lon = float(props["longitude_min"]) + pu * (float(props["longitude_max"])
                                                    - float(props["longitude_min"]))
        lat = float(props["latitude_min"]) + pv * (float(props["latitude_max"])
                                                   - float(props["latitude_min"]))
        cl = np.cos(lat)
        out = np.stack([cl * np.sin(lon), -np.sin(lat), cl * np.cos(lon)], axis=-1)
        outside = None
    elif ptype == "CENTRAL_CYLINDRICAL":
        radius = float(props.get("central_cylindrical_radius", 1.0))
        u0 = float(props["central_cylindrical_range_u_min"])
        u1 = float(props["central_cylindrical_range_u_max"])
        v0 = float(props["central_cylindrical_range_v_min"]) / radius
        v1 = float(props["central_cylindrical_range_v_max"]) / radius
        lon = u0 + pu * (u1 - u0)
        h = v0 + pv * (v1 - v0)
        out = _normalise(np.sin(lon), -h, np.cos(lon))
        outside = None
    elif ptype == "MIRRORBALL":
        dx = 2.0 * pu - 1.0
        dz = 2.0 * pv - 1.0
        q = dx * dx + dz * dz
        outside = q > 1.0
        dy = -np.sqrt(np.clip(1.0 - q, 0.0, None))
        # Reflect I = (0,−1,0) about the ball normal; this camera looks along its −y (Blender −Z).
        t = -2.0 * dy
        px, py, pz = t * dx, t * dy + 1.0, t * dz
        out = np.stack([px, -pz, -py], axis=-1)
    elif ptype == "EQUIANGULAR_CUBEMAP_FACE":
        ty = np.tan((0.5 - pu) * math.pi / 2)
        tz = np.tan((pv - 0.5) * math.pi / 2)
        out = _normalise(-ty, -tz, np.ones_like(ty))
        outside = None
    else:
        raise AddonError(f"panorama type {ptype!r} is not supported")
    if clip and outside is not None:
        out[outside] = np.nan
    return out


