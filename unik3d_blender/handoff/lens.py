"""The pinhole a hand-off file describes a camera with, numpy only.

USD and Alembic cameras, and the `worldToNDC` matrix of an EXR, are pinholes. A pinhole rig
camera is itself; a fisheye (or the exact rig over a fisheye) is described by the pinhole its
ST-maps undistort to (`lens.stmap.target_pinhole`'s rule: the plate's own scale at its optical
centre), so a compositor that undistorts with the ST-maps and re-projects with this camera
lines up; a panorama has none.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..lens.rays import rays_from_props
from ..lens.stmap import Pinhole, central_pinhole, pinhole_from_rays

# Panoramic lenses no pinhole can show.
PANORAMAS = ("EQUIRECTANGULAR", "CENTRAL_CYLINDRICAL", "MIRRORBALL", "EQUIANGULAR_CUBEMAP_FACE")
SENSOR_WIDTH = 36.0


def is_panorama(props: Mapping[str, Any]) -> bool:
    return props.get("type") == "PANO" and props.get("panorama_type") in PANORAMAS


def export_pinhole(props: Mapping[str, Any], width: int, height: int,
                   rays: np.ndarray | None = None) -> Pinhole | None:
    """The pinhole for a camera of Blender properties `props` at width × height (its rays, when
    the properties alone do not give them: the exact rig's ray map); None for a panorama."""
    if is_panorama(props):
        return None
    if rays is None:
        rays = rays_from_props(props, width, height)
    if props.get("type") == "PERSP":
        return pinhole_from_rays(rays)
    return central_pinhole(rays)


def pinhole_props(pinhole: Pinhole) -> dict[str, Any]:
    """Blender PERSP camera properties that render `pinhole` (square pixels: its fx; a
    horizontal 36 mm sensor; shift as Cycles measures it, in widths): cx = W/2 − shift_x·W,
    cy = H/2 + shift_y·W."""
    w, h = float(pinhole.width), float(pinhole.height)
    return {"type": "PERSP", "sensor_fit": "HORIZONTAL", "sensor_width": SENSOR_WIDTH,
            "sensor_height": SENSOR_WIDTH * h / w, "lens": pinhole.fx * SENSOR_WIDTH / w,
            "shift_x": (w / 2.0 - pinhole.cx) / w, "shift_y": (pinhole.cy - h / 2.0) / w}
