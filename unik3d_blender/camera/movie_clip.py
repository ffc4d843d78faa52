"""The plate's lens in Blender's Movie Clip: the best of the tracker's distortion models
(`lens.distortion`) written into a clip's tracking camera."""
from __future__ import annotations

import os

import bpy
import numpy as np

from ..errors import AddonError
from ..lens.distortion import LensFit, fit_lens
from . import rig
from .rays import camera_rays


def apply_to_clip(clip, fit: LensFit, *, sensor_width_mm: float = 36.0) -> None:
    """Write `fit` into a Movie Clip's tracking camera (Blender's frame: principal point from
    the bottom-left corner, in pixels)."""
    w, h = clip.size
    cam = clip.tracking.camera
    cam.sensor_width = float(sensor_width_mm)
    cam.pixel_aspect = 1.0
    cam.units = "PIXELS"
    cam.distortion_model = fit.model
    cam.focal_length_pixels = fit.focal_px
    cam.principal_point_pixels = (fit.cx, h - fit.cy)
    for name in ("k1", "k2", "k3", "division_k1", "division_k2", "nuke_k1", "nuke_k2",
                 "brown_k1", "brown_k2", "brown_k3", "brown_k4", "brown_p1", "brown_p2"):
        setattr(cam, name, float(fit.coeffs.get(name, 0.0)))


def make_movie_clip(image_path: str, rays: np.ndarray, *, name: str | None = None,
                    clip=None) -> tuple[object, LensFit, list[LensFit]]:
    """Create (or update `clip`) a Movie Clip of the plate file whose tracking camera carries the
    best-fitting model; the choice and every model's residual are stored on the clip
    (`unik3d_lens_model`, `unik3d_lens_rms_px`, `unik3d_lens_fits`). Checks everything before
    creating anything."""
    best, fits = fit_lens(rays)
    path = os.path.abspath(os.fspath(image_path))
    if clip is None:
        if not os.path.isfile(path):
            raise AddonError(f"{path}: the plate file for the Movie Clip does not exist")
        try:
            clip = bpy.data.movieclips.load(path)
        except RuntimeError as exc:
            raise AddonError(f"{path}: Blender cannot open it as a Movie Clip ({str(exc).splitlines()[0]})") from None
        if name:
            clip.name = name
    if tuple(clip.size) != (rays.shape[1], rays.shape[0]):
        raise AddonError(f"the Movie Clip is {clip.size[0]}×{clip.size[1]} but the rays are "
                         f"{rays.shape[1]}×{rays.shape[0]}")
    apply_to_clip(clip, best)
    clip["unik3d_lens_model"] = best.model
    clip["unik3d_lens_rms_px"] = best.rms_px
    clip["unik3d_lens_fits"] = {f.model: f.rms_px for f in fits}
    return clip, best, fits


def clip_for_camera(camera_obj, image_path: str) -> str:
    """Make the Movie Clip for a UniK3D camera's plate (`image_path`) from the camera's rays;
    returns the line to show. A lens no model can express is skipped, saying so (not an error:
    the rest of the reconstruction stands)."""
    w, h = rig.rig_resolution(camera_obj)
    rays = camera_rays(camera_obj.data, w, h)
    try:
        clip, best, fits = make_movie_clip(image_path, rays, name=f"{camera_obj.name} Plate")
    except AddonError as exc:
        if "can express it" in str(exc):
            return f"skipped: {exc}"
        raise
    camera_obj["unik3d_movie_clip"] = clip.name
    others = ", ".join(f"{f.model} {f.rms_px:.3f}" for f in fits if f is not best)
    return f"{clip.name!r}: {best.summary()} (others, RMS px: {others})"
