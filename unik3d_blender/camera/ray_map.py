"""Reading an exact rig camera's stored ray map back as rays (what `camera_rays` returns
for a CUSTOM UniK3D camera), with the lookup its OSL shader does.

Kept apart from `osl_rig` (which builds rigs and imports the camera fit) so that the ray maths
(`lens`) can use it without an import cycle. bpy is imported only inside the functions.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import AddonError
from ..lens import ray_grid

# `unik3d_ray_map_layout` of a camera whose map is on the network grid; absent = one texel per
# photo pixel (every rig made before network maps existed).
NETWORK = "NETWORK"


def map_image(camera_data: Any) -> Any:
    """The camera's ray-map image datablock, or None."""
    import bpy
    name = camera_data.get("unik3d_ray_map_image")
    return bpy.data.images.get(name) if name else None


def map_pixels(image: Any) -> np.ndarray:
    """(H, W, 4) float32 RGBA of a map image, top row first."""
    w0, h0 = image.size
    px = np.empty(w0 * h0 * 4, dtype=np.float32)
    image.pixels.foreach_get(px)
    return px.reshape(h0, w0, 4)[::-1]


def rig_rays(camera_data: Any, width: int, height: int) -> np.ndarray:
    """(H, W, 3) rays of a rig camera rendered at width × height, looked up in its ray map as
    the shader does (bilinear on a network map, nearest texel on a full-size one); NaN where the
    map has no ray."""
    image = map_image(camera_data)
    if image is None:
        raise AddonError(f"camera {camera_data.name!r} is CUSTOM but not a UniK3D ray-map rig; "
                         "its rays are only known by rendering (synth/ray_render.py)")
    px = map_pixels(image)
    h0, w0 = px.shape[:2]
    if camera_data.get("unik3d_ray_map_layout") == NETWORK:
        w, h = (int(v) for v in camera_data["unik3d_ray_map_resolution"])
        pads = [int(v) for v in camera_data["unik3d_ray_map_paddings"]]
        # Pixel centres of the requested grid, in the photo's pixel coordinates.
        cols = (np.arange(width) + 0.5) * (w / width)
        rows = (np.arange(height) + 0.5) * (h / height)
        rgba = ray_grid.upsample_rays(px[..., :3], pads, h, w, rows=rows, cols=cols, normalise=False)
        alpha = ray_grid.upsample_rays(np.repeat(px[..., 3:], 3, axis=2), pads, h, w, rows=rows,
                                       cols=cols, normalise=False)[..., 0]
        norm = np.linalg.norm(rgba.astype(np.float64), axis=-1, keepdims=True)
        rays = rgba / np.maximum(norm, 1e-12)
        rays[(alpha < 0.5) | (norm[..., 0] < 1e-5)] = np.nan
        return rays.astype(np.float64)
    px = px.astype(np.float64)
    # Pixel centres of the requested grid → nearest texel, like the shader's "closest" lookup.
    cols = np.minimum(((np.arange(width) + 0.5) / width * w0).astype(int), w0 - 1)
    rows = np.minimum(((np.arange(height) + 0.5) / height * h0).astype(int), h0 - 1)
    sub = px[rows][:, cols]
    rays = sub[..., :3].copy()
    rays[sub[..., 3] < 0.5] = np.nan
    return rays
