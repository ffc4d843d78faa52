"""Fit a Blender camera to a predicted ray field (least squares on angles, numpy only).

Each Blender camera model is written as a handful of well-conditioned parameters that map to
Blender properties; rays are always computed through `lens.rays_from_props`, so the fit,
its reported error and `camera_rays` agree by construction. A closed-form linear solve gives the
start (exact for a field that came from that model) and a small Levenberg–Marquardt on the
ray-vector residual (≈ angle for small errors) refines it for real lenses.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..errors import AddonError
from .least_squares import levenberg_marquardt
from .rays import rays_from_props

# Simplest first: AUTO keeps the first model whose error is within the tolerance of the best.
KINDS = ("PERSP", "FISHEYE_EQUIDISTANT", "FISHEYE_EQUISOLID", "EQUIRECTANGULAR",
         "CENTRAL_CYLINDRICAL", "FISHEYE_LENS_POLYNOMIAL")
SENSOR_MM = 36.0          # sensor size on the fitted side of every fitted camera
FIT_SAMPLES = 2048        # rays used for the least squares (a regular sub-grid)
EVAL_PIXELS = 100_000     # the final error is measured on a regular grid of this many pixels
_TOL_ABS_DEG = 0.01       # AUTO: a simpler model wins when within this of the best …
_TOL_REL = 0.05           # … or within 5 % of it


def _f32(x: float) -> float:
    """Round to what a Blender float property stores."""
    return float(np.float32(x))


@dataclass
class CameraFit:
    """A fitted Blender camera and how far its rendered rays are from the target rays."""
    kind: str
    params: dict[str, Any]
    resolution: tuple[int, int]
    residual_deg: float = float("nan")
    max_deg: float = float("nan")
    p95_deg: float = float("nan")
    median_deg: float = float("nan")
    coverage: float = float("nan")  # fraction of valid target pixels the camera gives a ray
    candidates: dict[str, float] = field(default_factory=dict)   # AUTO score of each kind tried
    seconds: float = 0.0

    @property
    def is_panorama(self) -> bool:
        return self.params.get("type") == "PANO"

    def rays(self) -> np.ndarray:
        """(H, W, 3) OpenCV rays of this camera at its resolution (NaN where none)."""
        w, h = self.resolution
        return rays_from_props(self.params, w, h)

    def apply(self, camera_data: Any, scene: Any = None) -> Any:
        """Set every ray-relevant property of a `bpy.types.Camera` (and the scene resolution)."""
        p = self.params
        if (p.get("panorama_type") == "CENTRAL_CYLINDRICAL"
                and not _has_panorama_type(camera_data, "CENTRAL_CYLINDRICAL")):
            raise AddonError("this Blender version has no CENTRAL_CYLINDRICAL panorama; "
                             "fit with another kind")
        camera_data.type = p["type"]
        if p["type"] == "PANO":
            camera_data.panorama_type = p["panorama_type"]
        camera_data.sensor_fit = p["sensor_fit"]
        for name, value in p.items():
            if name in ("type", "panorama_type", "sensor_fit"):
                continue
            setattr(camera_data, name, value)
        if p["type"] == "PERSP":
            camera_data.lens_unit = "MILLIMETERS"
        camera_data["unik3d_fit_kind"] = self.kind
        camera_data["unik3d_fit_residual_deg"] = float(self.residual_deg)
        camera_data["unik3d_fit_max_deg"] = float(self.max_deg)
        if scene is not None:
            render = scene.render
            render.resolution_x, render.resolution_y = self.resolution
            render.resolution_percentage = 100
            render.pixel_aspect_x = render.pixel_aspect_y = 1.0
        return camera_data

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "params": dict(self.params),
            "resolution": list(self.resolution),
            "residual_deg": self.residual_deg,
            "max_deg": self.max_deg,
            "p95_deg": self.p95_deg,
            "median_deg": self.median_deg,
            "coverage": self.coverage,
            "candidates": dict(self.candidates),
            "seconds": self.seconds,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraFit":
        keys = ("residual_deg", "max_deg", "p95_deg", "median_deg", "coverage", "seconds")
        return cls(kind=d["kind"], params=dict(d["params"]), resolution=tuple(d["resolution"]),
                   candidates=dict(d.get("candidates", {})),
                   **{k: float(d[k]) for k in keys if k in d})


def _has_panorama_type(camera_data: Any, name: str) -> bool:
    """Whether the Blender of this camera datablock has the panorama type `name` (4.2 has no
    CENTRAL_CYLINDRICAL); read from the datablock's own RNA, so the maths needs no bpy."""
    rna = getattr(camera_data, "bl_rna", None)
    if rna is None:
        return True
    return name in rna.properties["panorama_type"].enum_items.keys()


# --------------------------------------------------------------------------------------------
# Angles and sampling

def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between unit-ray arrays (…,3) in degrees, from the chord (accurate near 0°)."""
    d = a - b
    chord = np.sqrt(np.einsum("...i,...i->...", d, d))
    return np.degrees(2.0 * np.arcsin(np.clip(chord * 0.5, 0.0, 1.0)))


@dataclass(frozen=True)
class RayField:
    """A ray field of height × width pixels as the fit reads it: `at(rows, cols)` gives the
    (len(rows), len(cols), 3) rays of a grid of pixels, `valid` the (H, W) mask of pixels with a
    ray, or None when every pixel has one. `RayField.of(array)` wraps a full array; a prediction
    the worker sent as samples gives a field that answers the grids of `sample_grids` only."""
    height: int
    width: int
    at: Callable[[np.ndarray, np.ndarray], np.ndarray]
    valid: np.ndarray | None = None

    @classmethod
    def of(cls, rays: Any, valid: np.ndarray | None = None) -> "RayField":
        if isinstance(rays, RayField):
            return rays
        arr = np.asarray(rays)
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise AddonError(f"fit_camera: rays must be an (H, W, 3) array, got shape {arr.shape}")
        if not np.issubdtype(arr.dtype, np.floating):
            arr = arr.astype(np.float64)
        return cls(arr.shape[0], arr.shape[1], lambda r, c: arr[r[:, None], c[None, :]],
                   _valid_mask(arr) if valid is None else valid)

    def count(self) -> int:
        return self.height * self.width if self.valid is None else int(self.valid.sum())


def _validate(rays: Any, valid: np.ndarray | None = None) -> RayField:
    field = RayField.of(rays, valid)
    if field.height < 2 or field.width < 2:
        raise AddonError(f"fit_camera: ray field {field.width}×{field.height} is too small")
    return field


def _valid_mask(arr: np.ndarray) -> np.ndarray | None:
    """Pixels with a finite, non-zero ray (NaN/inf/zero = no ray), None when that is every
    pixel. Computed in bands of rows, so a 12 MP field needs no full-size float temporary."""
    valid = np.empty(arr.shape[:2], bool)
    band = max(1, (1 << 20) // max(1, arr.shape[1]))
    with np.errstate(invalid="ignore", over="ignore"):
        for r in range(0, arr.shape[0], band):
            sq = np.einsum("...i,...i->...", arr[r:r + band], arr[r:r + band])
            np.logical_and(np.isfinite(sq), sq > 1e-24, out=valid[r:r + band])
    return None if valid.all() else valid


def _subgrid(h: int, w: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row/column indices of a regular sub-grid with about n points, always including the borders."""
    step = max(1.0, math.sqrt(h * w / n))
    rows = np.unique(np.round(np.linspace(0, h - 1, max(2, int(round(h / step))))).astype(np.int64))
    cols = np.unique(np.round(np.linspace(0, w - 1, max(2, int(round(w / step))))).astype(np.int64))
    return rows, cols


def _eval_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    if h * w > EVAL_PIXELS:
        return _subgrid(h, w, EVAL_PIXELS)
    return np.arange(h), np.arange(w)


def sample_grids(height: int, width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (rows, cols) grids whose rays `fit_camera` reads from a field in which every pixel
    has a ray: the least-squares samples and the grid the final error is measured on."""
    return [_subgrid(height, width, FIT_SAMPLES), _eval_grid(height, width)]


@dataclass
class _Samples:
    """Valid target rays with their pixel-centre coordinates."""
    u: np.ndarray
    v: np.ndarray
    rays: np.ndarray
    width: int
    height: int
    grid_rows: np.ndarray | None = None  # (R, C) index into the sample arrays, −1 where invalid
    edge_u: np.ndarray | None = None  # the first and last valid pixel of every full-res row:
    edge_v: np.ndarray | None = None  # the farthest valid pixels from any centre lie among them


def _row_extremes(valid: np.ndarray | None, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel centres of each row's first and last valid pixel (`valid` None: every pixel)."""
    if valid is None:   # the usual predicted field: no scan of a full-size mask needed
        rows = np.arange(h)
        u = np.concatenate([np.zeros(h), np.full(h, w - 1.0)]) + 0.5
        return u, np.concatenate([rows, rows]) + 0.5
    any_row = valid.any(axis=1)
    first = np.argmax(valid, axis=1)
    last = w - 1 - np.argmax(valid[:, ::-1], axis=1)
    rows = np.nonzero(any_row)[0]
    u = np.concatenate([first[rows], last[rows]]) + 0.5
    v = np.concatenate([rows, rows]) + 0.5
    return u.astype(np.float64), v.astype(np.float64)


def _samples(field: RayField, rows: np.ndarray, cols: np.ndarray) -> _Samples:
    """Valid rays on the sub-grid rows × cols, as float64 unit vectors."""
    h, w = field.height, field.width
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    grid = field.at(rows, cols)
    if field.valid is None:
        ok = np.ones(rr.shape, bool)
        rays = grid.reshape(-1, 3).astype(np.float64)
    else:
        ok = field.valid[rr, cc]
        rays = grid[ok].astype(np.float64)
    index = np.full(rr.shape, -1, dtype=np.int64)
    index[ok] = np.arange(int(ok.sum()))
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    edge_u, edge_v = _row_extremes(field.valid, h, w)
    return _Samples(u=cc[ok] + 0.5, v=rr[ok] + 0.5, rays=rays, width=w, height=h,
                    grid_rows=index, edge_u=edge_u, edge_v=edge_v)


# --------------------------------------------------------------------------------------------
# The models: parameters ↔ Blender properties, and a closed-form start

def _sensor_props(w: int, h: int) -> tuple[dict[str, Any], int]:
    """Sensor fit on the larger side with SENSOR_MM there; returns (props, fitted side in px)."""
    if w >= h:
        return {"sensor_fit": "HORIZONTAL", "sensor_width": SENSOR_MM,
                "sensor_height": max(1.0, SENSOR_MM * h / w)}, w
    return {"sensor_fit": "VERTICAL", "sensor_height": SENSOR_MM,
            "sensor_width": max(1.0, SENSOR_MM * w / h)}, h


def _lstsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.lstsq(a, b, rcond=None)[0]


# PERSP: p = (f [px], cx, cy)
def _persp_props(p: np.ndarray, w: int, h: int) -> dict[str, Any]:
    sensor, side = _sensor_props(w, h)
    f, cx, cy = p
    lens = f * SENSOR_MM / side
    if lens < 1.0:  # Blender's lens minimum is 1 mm: widen the sensor instead (FoV > 174°)
        size = SENSOR_MM / lens
        lens = 1.0
        key = "sensor_width" if sensor["sensor_fit"] == "HORIZONTAL" else "sensor_height"
        other = "sensor_height" if key == "sensor_width" else "sensor_width"
        sensor[other] = max(1.0, sensor[other] * size / SENSOR_MM)
        sensor[key] = size
    return {"type": "PERSP", **sensor, "lens": lens,
            "shift_x": (w / 2.0 - cx) / side, "shift_y": (cy - h / 2.0) / side}


def _persp_init(s: _Samples) -> np.ndarray | None:
    front = s.rays[:, 2] > math.cos(math.radians(80.0))
    if front.sum() < 8:
        return None
    x = s.rays[front, 0] / s.rays[front, 2]
    y = s.rays[front, 1] / s.rays[front, 2]
    n = len(x)
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[:n, 1] = x, 1.0
    a[n:, 0], a[n:, 2] = y, 1.0
    p = _lstsq(a, np.concatenate([s.u[front], s.v[front]]))
    if not p[0] > 0:
        return None
    return p


def _angle_vector(rays: np.ndarray, g: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(g(θ)·x/ρ, g(θ)·y/ρ): the radial image position of each ray for a fisheye law g."""
    theta = np.arccos(np.clip(rays[:, 2], -1.0, 1.0))
    rho = np.hypot(rays[:, 0], rays[:, 1])
    safe = np.where(rho > 1e-12, rho, 1.0)
    gt = g(theta)
    return gt * rays[:, 0] / safe, gt * rays[:, 1] / safe


# FISHEYE_EQUIDISTANT: p = (fov, shift_x, shift_y)
def _equidistant_props(p: np.ndarray, w: int, h: int) -> dict[str, Any]:
    sensor, _ = _sensor_props(w, h)
    return {"type": "PANO", "panorama_type": "FISHEYE_EQUIDISTANT", **sensor,
            "fisheye_fov": float(p[0]), "shift_x": float(p[1]), "shift_y": float(p[2])}


def _equidistant_init(s: _Samples) -> np.ndarray | None:
    # θ·(x/ρ) = fov·(u/W + sx − ½) and −θ·(y/ρ) = fov·(1 − v/H + sy − ½): linear in fov, fov·s.
    ax, ay = _angle_vector(s.rays, lambda t: t)
    n = len(ax)
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[:n, 1] = s.u / s.width - 0.5, 1.0
    a[n:, 0], a[n:, 2] = 0.5 - s.v / s.height, 1.0
    fov, c1, c2 = _lstsq(a, np.concatenate([ax, -ay]))
    if not fov > 0:
        return None
    return np.array([fov, c1 / fov, c2 / fov])


# FISHEYE_EQUISOLID: p = (lens/pitch [px], cx, cy)
def _pitch(w: int, h: int) -> float:
    return SENSOR_MM / max(w, h)


def _equisolid_props(p: np.ndarray, w: int, h: int, fov: float = 2 * math.pi) -> dict[str, Any]:
    sensor, _ = _sensor_props(w, h)
    k, cx, cy = p[:3]
    return {"type": "PANO", "panorama_type": "FISHEYE_EQUISOLID", **sensor,
            "fisheye_lens": float(k * _pitch(w, h)), "fisheye_fov": float(fov),
            "shift_x": (w / 2.0 - cx) / w, "shift_y": (cy - h / 2.0) / h}


def _equisolid_init(s: _Samples) -> np.ndarray | None:
    ax, ay = _angle_vector(s.rays, lambda t: 2.0 * np.sin(t / 2.0))
    n = len(ax)
    a = np.zeros((2 * n, 3))
    a[:n, 0], a[:n, 1] = ax, 1.0
    a[n:, 0], a[n:, 2] = ay, 1.0
    p = _lstsq(a, np.concatenate([s.u, s.v]))
    if not p[0] > 0:
        return None
    return p


# FISHEYE_LENS_POLYNOMIAL: p = (cx, cy, q0..q4) with θ = Σ qₙ (r/R)ⁿ, R = half the diagonal
def _poly_scale(w: int, h: int) -> float:
    return 0.5 * math.hypot(w, h)


def _poly_props(p: np.ndarray, w: int, h: int, fov: float | None = None) -> dict[str, Any]:
    sensor, _ = _sensor_props(w, h)
    cx, cy = p[:2]
    q = p[2:]
    r_mm = _poly_scale(w, h) * _pitch(w, h)  # R in mm
    props = {"type": "PANO", "panorama_type": "FISHEYE_LENS_POLYNOMIAL", **sensor,
             "shift_x": (w / 2.0 - cx) / w, "shift_y": (cy - h / 2.0) / h,
             "fisheye_fov": float(fov if fov is not None else 31.4)}
    for i in range(5):
        props[f"fisheye_polynomial_k{i}"] = float(-q[i] / r_mm ** i)
    return props


def _poly_init(s: _Samples, centre: np.ndarray) -> np.ndarray:
    """θ(r) by linear least squares about a fixed centre."""
    cx, cy = centre
    rr = np.hypot(s.u - cx, s.v - cy) / _poly_scale(s.width, s.height)
    theta = np.arccos(np.clip(s.rays[:, 2], -1.0, 1.0))
    a = np.stack([rr ** i for i in range(5)], axis=1)
    q = _lstsq(a, theta)
    return np.concatenate([[cx, cy], q])


def _all_u_v(s: _Samples) -> tuple[np.ndarray, np.ndarray]:
    if s.edge_u is None:
        return s.u, s.v
    return np.concatenate([s.u, s.edge_u]), np.concatenate([s.v, s.edge_v])


def _poly_fov(p: np.ndarray, w: int, h: int, s: _Samples) -> float:
    """FoV that keeps every valid pixel inside the image circle (|θ| ≤ fov/2), with a margin."""
    u, v = _all_u_v(s)
    rr = np.hypot(u - p[0], v - p[1]) / _poly_scale(w, h)
    theta = np.polyval(p[2:][::-1], rr)
    return float(min(31.4, max(0.175, 2.0 * np.abs(theta).max() * 1.002 + 1e-4)))


def _equisolid_fov(p: np.ndarray, w: int, h: int, s: _Samples) -> float:
    """FoV whose image circle (2·lens·sin(fov/4)) holds every valid pixel, with a margin."""
    u, v = _all_u_v(s)
    r = np.hypot(u - p[1], v - p[2]).max() * (1.0 + 1e-3) + 1e-3
    x = r / (2.0 * p[0])
    return float(max(0.175, 4.0 * math.asin(min(1.0, x))))


# EQUIRECTANGULAR: p = (lon_min, lon_max, lat_min, lat_max)
def _equirect_props(p: np.ndarray, w: int, h: int) -> dict[str, Any]:
    """Longitude/latitude at the left/right and bottom/top edges → Blender properties.

    Blender limits the latitude range to ±90°; a field that reaches further (over a pole) keeps
    its scale and moves the excess into shift_y, which slides the panorama window.
    """
    sensor, _ = _sensor_props(w, h)
    half = math.pi / 2
    lat0, lat1 = float(p[2]), float(p[3])
    span = lat1 - lat0
    shift_y = 0.0
    if (lat0 < -half or lat1 > half) and 0 < abs(span) <= math.pi:
        lo = min(max(lat0, -half), half - span) if span > 0 else min(max(lat0, -half - span), half)
        shift_y = (lat0 - lo) / span
        lat0, lat1 = lo, lo + span
    wrap = 2 * math.pi * round((p[0] + p[1]) / (4 * math.pi))  # centre longitude into ±180°
    return {"type": "PANO", "panorama_type": "EQUIRECTANGULAR", **sensor,
            "shift_x": 0.0, "shift_y": shift_y,
            "longitude_min": float(p[0] - wrap), "longitude_max": float(p[1] - wrap),
            "latitude_min": float(np.clip(lat0, -half, half)),
            "latitude_max": float(np.clip(lat1, -half, half))}


def _longitude(s: _Samples) -> np.ndarray:
    """Longitude of each sample, continuous along the image rows (a seam may lie inside)."""
    lon = np.arctan2(s.rays[:, 0], s.rays[:, 2])
    if s.grid_rows is None:
        return lon
    pu = s.u / s.width
    line = None  # (lon at pu=0, lon per unit pu) of the first usable row: every row's branch
    for row in s.grid_rows:
        sel = row[row >= 0]
        if len(sel) == 0:
            continue
        lon[sel] = np.unwrap(lon[sel])
        if line is None:
            if len(sel) > 1:
                line = _lstsq(np.stack([np.ones(len(sel)), pu[sel]], axis=1), lon[sel])
        else:
            k = np.round(np.median(lon[sel] - (line[0] + line[1] * pu[sel])) / (2 * math.pi))
            lon[sel] -= 2 * math.pi * k
    return lon


def _equirect_init(s: _Samples) -> np.ndarray | None:
    lon = _longitude(s)
    lat = np.arcsin(np.clip(-s.rays[:, 1], -1.0, 1.0))
    ones = np.ones_like(s.u)
    l0, dl = _lstsq(np.stack([ones, s.u / s.width], axis=1), lon)
    b0, db = _lstsq(np.stack([ones, 1.0 - s.v / s.height], axis=1), lat)
    return np.array([l0, l0 + dl, b0, b0 + db])


# CENTRAL_CYLINDRICAL: p = (u_min, u_max, v_min, v_max), radius 1
def _cylinder_props(p: np.ndarray, w: int, h: int) -> dict[str, Any]:
    sensor, _ = _sensor_props(w, h)
    wrap = 2 * math.pi * round((p[0] + p[1]) / (4 * math.pi))
    return {"type": "PANO", "panorama_type": "CENTRAL_CYLINDRICAL", **sensor,
            "shift_x": 0.0, "shift_y": 0.0,
            "central_cylindrical_range_u_min": float(p[0] - wrap),
            "central_cylindrical_range_u_max": float(p[1] - wrap),
            "central_cylindrical_range_v_min": float(p[2]),
            "central_cylindrical_range_v_max": float(p[3]),
            "central_cylindrical_radius": 1.0}


def _cylinder_init(s: _Samples) -> np.ndarray | None:
    lon = _longitude(s)
    hgt = -s.rays[:, 1] / np.maximum(np.hypot(s.rays[:, 0], s.rays[:, 2]), 1e-9)
    ones = np.ones_like(s.u)
    l0, dl = _lstsq(np.stack([ones, s.u / s.width], axis=1), lon)
    h0, dh = _lstsq(np.stack([ones, 1.0 - s.v / s.height], axis=1), hgt)
    return np.array([l0, l0 + dl, h0, h0 + dh])


# --------------------------------------------------------------------------------------------
# The ray residual (minimised by least_squares.levenberg_marquardt)

def _residual_fn(to_props: Callable[[np.ndarray], dict[str, Any]], s: _Samples):
    target = s.rays.reshape(-1)

    def residual(p: np.ndarray) -> np.ndarray:
        rays = rays_from_props(to_props(p), s.width, s.height, s.u, s.v, clip=False)
        out = rays.reshape(-1) - target
        return np.where(np.isfinite(out), out, 2.0)

    return residual


def _round_props(props: dict[str, Any]) -> dict[str, Any]:
    return {k: (_f32(v) if isinstance(v, float) else v) for k, v in props.items()}


def _fit_kind(kind: str, s: _Samples) -> dict[str, Any] | None:
    """Best Blender properties of one kind for the samples, or None if the model cannot apply."""
    w, h = s.width, s.height
    if kind == "PERSP":
        p = _persp_init(s)
        if p is None:
            return None
        to_props = lambda q: _persp_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.array([abs(p[0]), w, h], float))
        return to_props(p)
    if kind == "FISHEYE_EQUIDISTANT":
        p = _equidistant_init(s)
        if p is None:
            return None
        to_props = lambda q: _equidistant_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.array([1.0, 1.0, 1.0]))
        return to_props(p)
    if kind == "FISHEYE_EQUISOLID":
        p = _equisolid_init(s)
        if p is None:
            return None
        to_props = lambda q: _equisolid_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.array([abs(p[0]), w, h], float))
        return _equisolid_props(p, w, h, _equisolid_fov(p, w, h, s))
    if kind == "FISHEYE_LENS_POLYNOMIAL":
        # Principal point from the equisolid solve (any radial lens gives a usable centre).
        e = _equisolid_init(s)
        centre = e[1:3] if e is not None else np.array([w / 2.0, h / 2.0])
        p = _poly_init(s, centre)
        to_props = lambda q: _poly_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.array([w, h, 1, 1, 1, 1, 1], float), iters=60)
        return _poly_props(p, w, h, _poly_fov(p, w, h, s))
    if kind == "EQUIRECTANGULAR":
        p = _equirect_init(s)
        to_props = lambda q: _equirect_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.ones(4))
        return to_props(p)
    if kind == "CENTRAL_CYLINDRICAL":
        p = _cylinder_init(s)
        if p is None:
            return None
        to_props = lambda q: _cylinder_props(q, w, h)  # noqa: E731
        p = levenberg_marquardt(_residual_fn(to_props, s), p, np.ones(4))
        return to_props(p)
    raise AddonError(f"fit_camera: unknown kind {kind!r} (use AUTO or one of {', '.join(KINDS)})")


def _errors(props: dict[str, Any], s: _Samples) -> tuple[np.ndarray, float]:
    """Per-sample angular errors where the camera renders a ray, and the covered fraction."""
    rays = rays_from_props(props, s.width, s.height, s.u, s.v, clip=True)
    covered = np.all(np.isfinite(rays), axis=-1)
    err = angles_deg(rays[covered], s.rays[covered])
    return err, float(covered.mean()) if covered.size else 0.0


def _score(err: np.ndarray, coverage: float) -> float:
    """Ranking score for AUTO: mean error, with uncovered pixels counted as 180°."""
    if err.size == 0:
        return math.inf
    return float(err.mean()) * coverage + 180.0 * (1.0 - coverage)


def evaluate(props: dict[str, Any], rays: Any, valid: np.ndarray | None = None) -> dict[str, float]:
    """Error statistics (degrees) of camera `props` against a full (H, W, 3) target field (or a
    `RayField`).

    Measured at every pixel centre up to EVAL_PIXELS pixels, beyond that on a regular grid of
    about that many (so `max_deg` of a huge field may miss its single worst pixel).
    """
    field = _validate(rays, valid)
    s = _samples(field, *_eval_grid(field.height, field.width))
    err, coverage = _errors(props, s)
    if err.size == 0:
        return {"residual_deg": math.nan, "max_deg": math.nan, "p95_deg": math.nan,
                "median_deg": math.nan, "coverage": coverage}
    return {"residual_deg": float(err.mean()), "max_deg": float(err.max()),
            "p95_deg": float(np.percentile(err, 95)), "median_deg": float(np.median(err)),
            "coverage": coverage}


def fit_pinhole(rays: Any) -> dict[str, Any]:
    """The closed-form PERSP start of `fit_camera(rays, "PERSP")` alone, on FIT_SAMPLES rays.

    No refinement and no full-field evaluation, so it is cheap enough for every frame of a video
    (whose camera cannot change type between keyframes); exact for pinhole rays. `rays` may be
    points: only their directions count. Returns the PERSP properties plus `hfov_deg` and
    `residual_deg` (mean angle on the samples); AddonError when too few rays look forward.
    """
    field = _validate(rays)
    h, w = field.height, field.width
    rows, cols = _subgrid(h, w, FIT_SAMPLES)
    with np.errstate(all="ignore"):
        s = _samples(field, rows, cols)
        p = _persp_init(s)
        if p is None:
            raise AddonError("fit_pinhole: fewer than 8 sampled rays look forward; not a pinhole view")
        props = _round_props(_persp_props(p, w, h))
        err, _ = _errors(props, s)
    return {**props, "hfov_deg": math.degrees(2.0 * math.atan(w / (2.0 * p[0]))),
            "residual_deg": float(err.mean()) if err.size else math.nan}


def _settled(scores: dict[str, float], last: str) -> bool:
    """AUTO may stop after `last` when its score is within _TOL_ABS_DEG: it is then chosen
    whatever the kinds not tried yet score, since a better best only tightens the tolerance,
    unless an earlier kind is within the tolerance of the best so far (it could still win)."""
    if scores[last] > _TOL_ABS_DEG:
        return False
    best = min(scores.values())
    limit = best + _TOL_ABS_DEG + _TOL_REL * best
    return all(v > limit for k, v in scores.items() if k != last)


def fit_camera(rays: Any, kind: str = "AUTO", *, kinds: tuple[str, ...] = KINDS) -> CameraFit:
    """Fit the Blender camera that best reproduces an (H, W, 3) OpenCV ray field (NaN = no ray).

    `kind` is "AUTO" (lowest error, the simpler model when the difference is tiny) or one of
    `KINDS`; `kinds` are the ones the target Blender has (`camera.rays.fit_camera` passes this
    Blender's). The reported errors are measured on the pixel-centre grid of the full field with
    the parameters rounded as Blender stores them.
    """
    t0 = time.perf_counter()
    field = _validate(rays)
    if field.count() < 16:
        raise AddonError(f"fit_camera: only {field.count()} valid rays in the field (need 16+)")
    h, w = field.height, field.width
    s = _samples(field, *_subgrid(h, w, FIT_SAMPLES))
    if len(s.u) < 16:  # a small valid region the regular grid missed: use every valid pixel
        s = _samples(field, np.arange(h), np.arange(w))

    if kind == "AUTO":
        kinds = tuple(k for k in KINDS if k in kinds)
    elif kind in KINDS:
        if kind not in kinds:
            raise AddonError(f"fit_camera: this Blender version has no {kind} camera")
        kinds = (kind,)
    else:
        raise AddonError(f"fit_camera: unknown kind {kind!r} (use AUTO or one of {', '.join(KINDS)})")

    fitted: dict[str, dict[str, Any]] = {}
    scores: dict[str, float] = {}
    for k in kinds:
        with np.errstate(all="ignore"):
            props = _fit_kind(k, s)
        if props is None:
            continue
        props = _round_props(props)
        fitted[k] = props
        err, coverage = _errors(props, s)
        scores[k] = _score(err, coverage)
        if _settled(scores, k):
            break
    if not fitted:
        raise AddonError(f"fit_camera: no {kind} camera fits this ray field")

    best = min(scores.values())
    tol = _TOL_ABS_DEG + _TOL_REL * best
    chosen = next(k for k in kinds if k in scores and scores[k] <= best + tol)
    params = dict(fitted[chosen])
    if params["type"] == "PANO" and "PERSP" in fitted:
        # Cycles panoramas ignore `lens`; EEVEE and the viewport draw them as perspective with it,
        # so give them the best perspective lens (same sensor) as the closest fallback.
        params["lens"] = fitted["PERSP"]["lens"]
    stats = evaluate(params, field)
    return CameraFit(kind=chosen, params=params, resolution=(w, h),
                     candidates={k: round(v, 6) for k, v in scores.items()},
                     seconds=time.perf_counter() - t0, **stats)
