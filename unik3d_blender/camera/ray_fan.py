"""Ray-fan visual: a wire mesh showing a sparse grid of the predicted rays (the camera's "pencil").

Each sampled pixel gives an edge from the camera centre to its ray's tip at `distance`, and the tips
are joined along the sampling grid, so the sheet of tips shows the field of view's shape — the
useful picture for lenses beyond 180°. Vertices are in camera-local coordinates (Blender camera:
OpenCV (x, y, z) → (x, −y, −z)), so the object sits at identity under the rig or the camera.
Viewport only: it does not render.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import AddonError


def fan_pixels(height: int, width: int, samples: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """The rows and columns of the fan's rays: about `samples` along the longer image side,
    always including the borders."""
    if samples < 2:
        raise AddonError(f"ray fan: samples must be at least 2, got {samples}")
    h, w = int(height), int(width)
    step = max(w, h) / (samples - 1)
    rows = np.unique(np.round(np.linspace(0, h - 1, max(2, int(round((h - 1) / step)) + 1))).astype(np.int64))
    cols = np.unique(np.round(np.linspace(0, w - 1, max(2, int(round((w - 1) / step)) + 1))).astype(np.int64))
    return rows, cols


def fan_geometry(rays: Any, distance: Any = None, samples: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) camera-local, edges (E, 2)) of the fan; vertex 0 is the camera centre.

    `distance`: a number, an (H, W) distance map (each ray gets its own length; NaN → median) or
    None (1 m). About `samples` rays along the longer image side, always including the borders.
    """
    arr = np.asarray(rays, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise AddonError(f"ray fan: rays must be an (H, W, 3) array, got shape {arr.shape}")
    h, w = arr.shape[:2]
    rows, cols = fan_pixels(h, w, samples)
    sub = arr[np.ix_(rows, cols)]
    if distance is not None and np.ndim(distance) != 0:
        dist = np.asarray(distance, dtype=np.float64)
        if dist.shape != (h, w):
            raise AddonError(f"ray fan: distance map shape {dist.shape} does not match the rays {(h, w)}")
        length = dist[np.ix_(rows, cols)]
        good = np.isfinite(length) & (length > 0)
        fill = float(np.median(dist[np.isfinite(dist) & (dist > 0)])) if good.any() else 1.0
        distance = np.where(good, length, fill)
    return fan_from_grid(sub, distance)


def fan_from_grid(sub: Any, distance: Any = None) -> tuple[np.ndarray, np.ndarray]:
    """`fan_geometry` from the rays of the fan's grid (`fan_pixels`) and their lengths: a
    number, one per ray, or None (1 m)."""
    sub = np.asarray(sub, dtype=np.float64)
    norm = np.linalg.norm(sub, axis=-1)
    valid = np.isfinite(norm) & (norm > 1e-12)
    if not valid.any():
        raise AddonError("ray fan: the ray field has no valid rays")
    unit = np.zeros_like(sub)
    unit[valid] = sub[valid] / norm[valid, None]

    if distance is None:
        length = np.ones(sub.shape[:2])
    elif np.ndim(distance) == 0:
        length = np.full(sub.shape[:2], float(distance))
    else:
        length = np.asarray(distance, dtype=np.float64)
    if not np.all(np.isfinite(length)) or np.any(length <= 0):
        raise AddonError("ray fan: distance must be positive")

    tips = unit * length[..., None]
    tips_local = np.stack([tips[..., 0], -tips[..., 1], -tips[..., 2]], axis=-1)
    index = np.full(valid.shape, -1, dtype=np.int64)
    index[valid] = np.arange(1, int(valid.sum()) + 1)
    verts = np.concatenate([np.zeros((1, 3)), tips_local[valid]], axis=0)

    edges = [np.stack([np.zeros(int(valid.sum()), dtype=np.int64), index[valid]], axis=1)]
    for a, b in ((index[:, :-1], index[:, 1:]), (index[:-1, :], index[1:, :])):
        both = (a >= 0) & (b >= 0)
        edges.append(np.stack([a[both], b[both]], axis=1))
    return verts.astype(np.float32), np.concatenate(edges, axis=0).astype(np.int32)


def build_ray_fan(rays: Any, distance: Any = None, *, samples: int = 16, name: str = "Ray fan",
                  collection: Any = None, parent: Any = None,
                  geometry: tuple[np.ndarray, np.ndarray] | None = None) -> Any:
    """A wire mesh object of the ray fan, linked to `collection` and parented (identity) to
    `parent`. `geometry`: the fan's (vertices, edges) when made already (`fan_from_grid`); then
    `rays` and `distance` are not read."""
    import bpy
    verts, edges = geometry if geometry is not None else fan_geometry(rays, distance, samples)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.ravel())
    mesh.edges.add(len(edges))
    mesh.edges.foreach_set("vertices", edges.ravel())
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    obj.display_type = "WIRE"
    obj.hide_render = True
    (collection or bpy.context.scene.collection).objects.link(obj)
    if parent is not None:
        obj.parent = parent
        obj.matrix_parent_inverse.identity()
    return obj
