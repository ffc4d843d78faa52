"""Compositing passes of one picture, numpy only: the channels, their world frame and the camera
matrices renderers put in an EXR header.

Channels (names as Nuke, Fusion and Blender's compositor read them; README "Passes"):

| channel | what |
|---|---|
| R, G, B | the photo, scene-linear (sRGB primaries) |
| A | 1 where there is a surface, 0 where there is none (sky, outside a fisheye's circle) |
| Z | depth along the optical axis (camera z), metres; 1e10 where there is no surface, as Blender's Depth pass |
| distance | distance from the camera centre along the ray, metres; 1e10 where none |
| P.X, P.Y, P.Z | world position, metres (after align, scale, along a tracked camera) |
| N.X, N.Y, N.Z | world-space unit normal of the surface, towards the camera; 0 where none |
| confidence | UniK3D's confidence (larger = less reliable) |

The world is Blender's (Z up) or, with up axis Y, Blender's exporters' Y-up frame
(x, y, z) → (x, z, −y). `worldToCamera` and `worldToNDC` follow the OpenEXR standard attributes
(Imath row-vector matrices, p' = p·M): camera space is RenderMan's (x right, y up, z forward),
NDC is (0, 0) at the top-left and (1, 1) at the bottom-right of the picture. worldToNDC maps
z to 1/depth so the matrix stays invertible.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..geometry.sampling import CV_TO_LOCAL
from ..lens.stmap import Pinhole
from . import exr

BACKGROUND_DEPTH = 1.0e10
COLOR = ("R", "G", "B")
POSITION = ("P.X", "P.Y", "P.Z")
NORMAL = ("N.X", "N.Y", "N.Z")
CHANNELS = (*COLOR, "A", "Z", "distance", *POSITION, *NORMAL, "confidence")
UP_AXES = ("Z", "Y")
# Blender camera-local (x right, y up, looking down −z) → RenderMan / OpenEXR camera space.
LOCAL_TO_RENDERMAN = np.diag([1.0, 1.0, -1.0, 1.0])
# Blender's Z-up world → the Y-up world its exporters write (forward −Z, up Y).
_Y_UP = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

# rows (y0, y1) → (points in the OpenCV camera frame (n, W, 3), confidence (n, W) or None,
# sRGB uint8 image rows (n, W, 3) or None); NaN points where there is no surface.
Rows = Callable[[int, int], tuple[np.ndarray, "np.ndarray | None", "np.ndarray | None"]]


def up_matrix(up_axis: str) -> np.ndarray:
    """Blender's world → the file's world for an up axis ("Z": unchanged, "Y": Y up)."""
    if up_axis not in UP_AXES:
        raise ValueError(f"up axis must be one of {UP_AXES}, got {up_axis!r}")
    return np.eye(4) if up_axis == "Z" else _Y_UP.copy()


def _srgb_table() -> np.ndarray:
    c = np.arange(256, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


_SRGB = _srgb_table()


def srgb_to_linear(u8: np.ndarray) -> np.ndarray:
    """sRGB bytes → scene-linear floats (the sRGB transfer function, per byte value)."""
    return _SRGB[np.asarray(u8, np.uint8)]


def surface_mask(points: np.ndarray) -> np.ndarray:
    """Where a pixel has a surface: finite points, away from the camera centre."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(points).all(axis=-1) & (np.einsum("...i,...i->...", points, points) > 0)


def normals(points: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit surface normals of a picture's points (any frame), towards the camera
    centre (the origin of `points`); 0 where undefined. Each pixel's two tangents are the
    differences to its row and column neighbours, taken on the side where the step is shorter,
    so that a pixel on an edge takes its own surface's side (planar surfaces come out exact)."""
    p = np.asarray(points)
    ok = surface_mask(p)
    safe = np.where(ok[..., None], p, 0.0)

    def tangent(axis: int) -> np.ndarray:
        n = p.shape[axis]
        if n < 2:
            return np.zeros_like(safe)
        a, b = [slice(None)] * 3, [slice(None)] * 3
        a[axis], b[axis] = slice(1, None), slice(None, -1)
        diff = safe[tuple(a)] - safe[tuple(b)]
        good = ok[tuple(a[:2])] & ok[tuple(b[:2])]
        length = np.where(good, np.einsum("...i,...i->...", diff, diff), np.inf)
        pad = [(0, 0)] * 3
        before, after = list(pad), list(pad)
        before[axis], after[axis] = (1, 0), (0, 1)
        # The step to the next pixel, and the one from the previous: the shorter of the two.
        fwd, bwd = np.pad(diff, after), np.pad(diff, before)
        lf = np.pad(length, after[:2], constant_values=np.inf)
        lb = np.pad(length, before[:2], constant_values=np.inf)
        return np.where((lf <= lb)[..., None], fwd, bwd)

    tu, tv = tangent(1), tangent(0)
    n = np.empty_like(tu)
    n[..., 0] = tu[..., 1] * tv[..., 2] - tu[..., 2] * tv[..., 1]
    n[..., 1] = tu[..., 2] * tv[..., 0] - tu[..., 0] * tv[..., 2]
    n[..., 2] = tu[..., 0] * tv[..., 1] - tu[..., 1] * tv[..., 0]
    length = np.sqrt(np.einsum("...i,...i->...", n, n))
    good = ok & (length > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.where(good[..., None], n / np.where(good, length, 1.0)[..., None], 0.0)
    flip = np.einsum("...i,...i->...", n, safe) > 0
    n[flip] *= -1.0
    return n


@dataclass
class Frame:
    """Where one picture's passes sit: `camera_to_world` (Blender camera-local → the file's
    world, 4×4), the data `scale` about the camera (Set Scale, stabilise), the lens as a pinhole
    (None for a panorama: no worldToNDC) and the picture size."""
    camera_to_world: np.ndarray
    width: int
    height: int
    pinhole: Pinhole | None = None
    scale: float = 1.0


def world_to_camera(frame: Frame) -> np.ndarray:
    """The OpenEXR `worldToCamera` matrix (Imath, row vectors)."""
    m = LOCAL_TO_RENDERMAN @ np.linalg.inv(np.asarray(frame.camera_to_world, np.float64))
    return m.T


def world_to_ndc(frame: Frame) -> np.ndarray | None:
    """The OpenEXR `worldToNDC` matrix (Imath, row vectors), None without a pinhole."""
    ph = frame.pinhole
    if ph is None:
        return None
    w, h = float(frame.width), float(frame.height)
    # On RenderMan camera coordinates (x, y up, z): u = fx·x/z + cx, v = −fy·y/z + cy (pixels).
    k = np.array([[ph.fx / w, 0.0, ph.cx / w, 0.0],
                  [0.0, -ph.fy / h, ph.cy / h, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, 1.0, 0.0]])
    return (k @ world_to_camera(frame).T).T


def attributes(frame: Frame, up_axis: str, notes: dict[str, str] | None = None) -> dict[str, exr.Attribute]:
    """The header: camera matrices, the world's up axis and units, and what made the file."""
    out: dict[str, exr.Attribute] = {
        "worldToCamera": ("m44f", world_to_camera(frame)),
        "software": ("string", "UniK3D for Blender"),
        "unik3d/upAxis": ("string", up_axis),
        "unik3d/units": ("string", "metres"),
    }
    ndc = world_to_ndc(frame)
    if ndc is not None:
        out["worldToNDC"] = ("m44f", ndc)
    for key, text in (notes or {}).items():
        out[f"unik3d/{key}"] = ("string", text)
    return out


def bands(rows: Rows, frame: Frame) -> exr.Bands:
    """The channels of rows y0..y1−1, from `rows` (a halo row above and below for the normals)."""
    m = np.asarray(frame.camera_to_world, np.float64)
    rot, origin = m[:3, :3], m[:3, 3]
    rot_n = rot / np.cbrt(abs(np.linalg.det(rot)))   # normals: the rotation only
    s = float(frame.scale)

    # Camera-local (OpenCV → Blender axes, data scale) to world in one 3×3 and an offset.
    to_world = (rot * CV_TO_LOCAL[None, :] * s).astype(np.float32)
    to_world_n = (rot_n * CV_TO_LOCAL[None, :]).astype(np.float32)
    origin32 = origin.astype(np.float32)

    def band(y0: int, y1: int) -> dict[str, np.ndarray]:
        a, b = max(0, y0 - 1), min(frame.height, y1 + 1)
        points, confidence, image = rows(a, b)
        points = np.asarray(points, np.float32)
        nrm = normals(points)[y0 - a: y0 - a + (y1 - y0)]
        points = points[y0 - a: y0 - a + (y1 - y0)]
        ok = surface_mask(points)
        safe = np.where(ok[..., None], points, np.float32(0.0))
        world = safe @ to_world.T + origin32
        world_n = nrm @ to_world_n.T
        safe = safe * np.float32(s)
        depth = np.where(ok, safe[..., 2], BACKGROUND_DEPTH)
        dist = np.where(ok, np.linalg.norm(safe, axis=-1), BACKGROUND_DEPTH)
        out = {"A": ok.astype(np.float32), "Z": depth, "distance": dist}
        for i, name in enumerate(POSITION):
            out[name] = np.where(ok, world[..., i], 0.0)
        for i, name in enumerate(NORMAL):
            out[name] = world_n[..., i]
        if confidence is None:
            out["confidence"] = np.zeros(ok.shape, np.float32)
        else:
            conf = np.asarray(confidence, np.float32)[y0 - a: y0 - a + (y1 - y0)]
            out["confidence"] = np.where(np.isfinite(conf), conf, 0.0)
        if image is None:
            lin = np.zeros(ok.shape + (3,), np.float32)
        else:
            lin = srgb_to_linear(np.asarray(image)[y0 - a: y0 - a + (y1 - y0), :, :3])
        for i, name in enumerate(COLOR):
            out[name] = lin[..., i]
        return out

    return band


def array_rows(points: np.ndarray, confidence: np.ndarray | None = None,
               image: np.ndarray | None = None) -> Rows:
    """`Rows` over whole arrays (a prediction's)."""
    def rows(y0: int, y1: int):
        return (points[y0:y1], None if confidence is None else confidence[y0:y1],
                None if image is None else image[y0:y1])
    return rows


def write(path: str, rows: Rows, frame: Frame, up_axis: str = "Z", half: bool = False,
          notes: dict[str, str] | None = None) -> None:
    """One passes EXR at `path` (the caller stages the name): float32 channels, or half."""
    kind = exr.HALF if half else exr.FLOAT
    channels = [exr.Channel(name, kind) for name in CHANNELS]
    exr.write(path, frame.width, frame.height, channels, bands(rows, frame),
              attributes(frame, up_axis, notes))


# -- passes from a grid of samples (a mesh's vertices) ----------------------------------------------
def grid_rows(rows_idx: np.ndarray, cols_idx: np.ndarray, grid_points: np.ndarray,
              grid_conf: np.ndarray | None, faces: np.ndarray, width: int,
              image: np.ndarray | None = None) -> Rows:
    """`Rows` at every pixel from samples on a grid (rows_idx × cols_idx, as `sample_indices`
    makes them; NaN where a grid pixel has no vertex), interpolated linearly on the grid's
    triangles (upper: (r, c), (r, c+1), (r+1, c); lower: (r, c+1), (r+1, c), (r+1, c+1)) that
    `faces` (gh−1, gw−1, 2) says exist, else the nearest grid vertex: the mesh as it renders,
    without its cut faces' smear across depth jumps. Exact on the grid pixels."""
    rows_idx = np.asarray(rows_idx, np.int64)
    cols_idx = np.asarray(cols_idx, np.int64)
    gp = np.asarray(grid_points, np.float64)
    gc = None if grid_conf is None else np.asarray(grid_conf, np.float64)
    gh, gw = len(rows_idx), len(cols_idx)

    def cell(idx: np.ndarray, n: int, pix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if len(idx) < 2:
            return np.zeros(len(pix), np.int64), np.zeros(len(pix))
        k = np.clip(np.searchsorted(idx, pix, side="right") - 1, 0, len(idx) - 2)
        return k, (pix - idx[k]) / (idx[k + 1] - idx[k])

    cj, s = cell(cols_idx, width, np.arange(width))

    def rows(y0: int, y1: int):
        ci, t = cell(rows_idx, 0, np.arange(y0, y1))
        R, C = np.broadcast_arrays(ci[:, None], cj[None, :])
        T, S = np.broadcast_arrays(t[:, None], s[None, :])
        r1, c1 = np.minimum(R + 1, gh - 1), np.minimum(C + 1, gw - 1)
        upper = (S + T) <= 1.0
        if gh > 1 and gw > 1:
            have = np.where(upper, faces[R, C, 0], faces[R, C, 1])
        else:
            have = np.zeros(R.shape, bool)

        def interp(g: np.ndarray) -> np.ndarray:
            a, b, c, d = g[R, C], g[R, c1], g[r1, C], g[r1, c1]
            if g.ndim == 3:
                S3, T3 = S[..., None], T[..., None]
                up = upper[..., None]
            else:
                S3, T3, up = S, T, upper
            lin = np.where(up, a + S3 * (b - a) + T3 * (c - a),
                           d + (1 - S3) * (c - d) + (1 - T3) * (b - d))
            near = g[np.where(T > 0.5, r1, R), np.where(S > 0.5, c1, C)]
            return np.where(have[..., None] if g.ndim == 3 else have, lin, near)

        pts = interp(gp)
        conf = None if gc is None else interp(gc)
        img = None if image is None else image[y0:y1]
        return pts, conf, img

    return rows


def grid_faces(rows_of_vertex: np.ndarray, cols_of_vertex: np.ndarray, triangles: np.ndarray,
               rows_idx: np.ndarray, cols_idx: np.ndarray) -> np.ndarray:
    """(gh−1, gw−1, 2) bool: which of each grid cell's two triangles a mesh has, from its
    triangles' vertices' pixels (any other triangle is ignored)."""
    gh, gw = len(rows_idx), len(cols_idx)
    faces = np.zeros((max(gh - 1, 0), max(gw - 1, 0), 2), bool)
    if len(triangles) == 0 or gh < 2 or gw < 2:
        return faces
    gi = np.searchsorted(rows_idx, rows_of_vertex)
    gj = np.searchsorted(cols_idx, cols_of_vertex)
    tri = np.asarray(triangles, np.int64)
    ti, tj = gi[tri], gj[tri]                        # (n, 3) grid coordinates of the corners
    r0, c0 = ti.min(axis=1), tj.min(axis=1)
    inside = (ti.max(axis=1) - r0 == 1) & (tj.max(axis=1) - c0 == 1) & (r0 < gh - 1) & (c0 < gw - 1)
    # Upper triangles have two corners on the cell's top row, lower ones two on its bottom row.
    lower = (ti == r0[:, None] + 1).sum(axis=1) == 2
    faces[r0[inside], c0[inside], lower[inside].astype(np.int64)] = True
    return faces
