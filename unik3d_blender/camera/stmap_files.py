"""ST-map files: the undistort / redistort maps of `lens.stmap` for a UniK3D camera, written as
32-bit float OpenEXR through Blender's image writer (and read back the same way)."""
from __future__ import annotations

import os

import bpy
import numpy as np

from .. import validate
from ..errors import AddonError
from ..lens.stmap import STMAP_FILES, Pinhole, stmaps, target_pinhole
from . import rig
from .rays import camera_rays


# Panoramas no pinhole can show: what they see wraps round (or reflects) past 180°.
NO_PINHOLE = ("EQUIRECTANGULAR", "CENTRAL_CYLINDRICAL", "MIRRORBALL")


def check_prediction(pred, exact_rig: str = "AUTO") -> None:
    """Before a build: refuse (one line) ST-maps for a prediction whose camera will be a
    panorama no pinhole can show, decided as the build decides (the fitted kind, and whether the
    exact rig takes over, whose ST-maps come from its rays)."""
    from .osl_rig import planned_camera
    kind, exact = planned_camera(pred.rays, exact_rig)
    if kind in NO_PINHOLE and not exact:
        raise AddonError(f"--stmap: the photo's camera is a panorama ({kind}): no pinhole can show it, "
                         "no ST-maps written")


def check_stmap_dir(folder: str | os.PathLike) -> str:
    """An existing folder the ST-maps can really be written to (a real write probe: permissions
    say nothing for root or a read-only mount), as an absolute path."""
    return validate.check_output_folder(folder, "ST-map")


def write_exr(path: str, rgba_bottom_first: np.ndarray) -> None:
    """A 32-bit float RGBA OpenEXR through Blender's image writer (no colour transform)."""
    h, w = rgba_bottom_first.shape[:2]
    img = bpy.data.images.new(os.path.basename(path), w, h, alpha=True, float_buffer=True)
    try:
        img.colorspace_settings.name = "Non-Color"
        img.pixels.foreach_set(np.ascontiguousarray(rgba_bottom_first, np.float32).reshape(-1))
        img.filepath_raw = path
        img.file_format = "OPEN_EXR"
        if hasattr(img, "use_half_precision"):
            img.use_half_precision = False
        img.save()
    finally:
        bpy.data.images.remove(img)


def read_exr(path: str) -> np.ndarray:
    """(H,W,4) float32 rows bottom first, as `write_exr` wrote them."""
    img = bpy.data.images.load(path, check_existing=False)
    try:
        img.colorspace_settings.name = "Non-Color"
        w, h = img.size
        buf = np.empty(w * h * 4, np.float32)
        img.pixels.foreach_get(buf)
        return buf.reshape(h, w, 4)
    finally:
        bpy.data.images.remove(img)


def write_stmaps(camera_obj, folder: str | os.PathLike, *, overscan: float = 0.0,
                 rays: np.ndarray | None = None, target: Pinhole | None = None) -> list[str]:
    """Write `<camera>_undistort.exr` and `<camera>_redistort.exr` for a UniK3D camera into
    `folder` (the rays: `rays`, else the camera's own at the photo's size); returns the paths.
    Both are written to scratch names and renamed only when both succeeded."""
    folder = check_stmap_dir(folder)
    if not (isinstance(overscan, (int, float)) and 0.0 <= overscan <= 1.0):
        raise AddonError(f"overscan must be between 0 and 1, got {overscan!r}")
    w, h = rig.rig_resolution(camera_obj)
    if rays is None:
        rays = camera_rays(camera_obj.data, w, h)
    kind = str(camera_obj.data.get("unik3d_fit_kind", camera_obj.data.type))
    if camera_obj.data.type == "PANO" and getattr(camera_obj.data, "panorama_type", "") in NO_PINHOLE:
        raise AddonError(f"camera {camera_obj.name!r} is a panorama ({kind}): no pinhole can show it, "
                         "no ST-maps written")
    target = target or target_pinhole(camera_obj.data, rays)
    if overscan:
        target = target.with_overscan(float(overscan))
    maps = stmaps(rays, target)
    base = bpy.path.clean_name(camera_obj.name)
    written, scratch = [], []
    try:
        for key in STMAP_FILES:
            path = os.path.join(folder, f"{base}_{key}.exr")
            tmp = os.path.join(folder, f".{base}_{key}.part{os.getpid()}.exr")
            scratch.append((tmp, path))
            write_exr(tmp, maps[key])
        for tmp, path in scratch:
            os.replace(tmp, path)
            written.append(path)
    except (OSError, RuntimeError) as exc:
        raise AddonError(f"{folder}: cannot write the ST-maps ({str(exc).splitlines()[0]})") from None
    finally:
        for tmp, _ in scratch:
            if os.path.exists(tmp):
                os.remove(tmp)
    camera_obj["unik3d_stmap_pinhole"] = [target.fx, target.fy, target.cx, target.cy,
                                          target.width, target.height]
    return written
