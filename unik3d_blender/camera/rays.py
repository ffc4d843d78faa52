"""A Blender camera ↔ its per-pixel rays (OpenCV frame): `camera_rays` for whatever kind it is
(the lens formulas of `lens.rays` for perspective and panoramic cameras, the stored ray map for
an exact rig), and `fit_camera` over the camera kinds this Blender has."""
from __future__ import annotations

from typing import Any

import numpy as np

from .. import compat
from ..errors import AddonError
from ..lens import camera_fit
from ..lens.rays import camera_props, rays_from_props
from .ray_map import rig_rays


def camera_rays(camera_data: Any, width: int, height: int, *, extrapolate: bool = False) -> np.ndarray:
    """(H, W, 3) unit rays in the OpenCV frame for a Blender camera rendered at width × height.

    NaN where the camera renders nothing (outside a fisheye circle), unless `extrapolate`, which
    continues the lens formula there so every pixel has a finite ray (what conditioning the model
    on a known camera needs). Works for PERSP and every panorama type, with shift and sensor fit;
    a CUSTOM camera made by `osl_rig` returns its ray map.
    """
    width, height = int(width), int(height)
    if width < 1 or height < 1:
        raise AddonError(f"camera_rays: resolution {width}×{height} must be at least 1×1")
    if getattr(camera_data, "type", None) == "CUSTOM":
        return rig_rays(camera_data, width, height)
    return rays_from_props(camera_props(camera_data), width, height, clip=not extrapolate)


def fit_camera(rays: Any, kind: str = "AUTO") -> camera_fit.CameraFit:
    """`lens.camera_fit.fit_camera` among the cameras this Blender can make: "AUTO" or one of
    `camera_fit.KINDS` (4.2 LTS has no CENTRAL_CYLINDRICAL panorama)."""
    kinds = tuple(k for k in camera_fit.KINDS if k == "PERSP" or k in compat.PANORAMA_TYPES)
    return camera_fit.fit_camera(rays, kind, kinds=kinds)
