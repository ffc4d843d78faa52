"""The reconstruction rig: a new collection holding an empty at the camera centre, rotated
(90°, 0, 0) so the scene stands upright (world Z up) and the camera looks along world +Y, with
the camera, mesh, point cloud and ray fan as its children (identity local transforms, geometry in
camera-local coordinates). World = (x_cv, z_cv, −y_cv).

The camera is the parametric fit, turned into the exact CUSTOM (OSL) rig (`osl_rig`) when asked
or when the fit is off by more than `osl_rig.EXACT_THRESHOLD_DEG`; `set_exact_rig` switches an
existing rig camera between the two and `write_camera_json` exports it as the official JSON.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from typing import Any

import bpy
from mathutils import Euler

from .. import compat
from ..errors import AddonError
from ..lens.camera_fit import CameraFit
from ..lens.camera_json import write_camera_json  # noqa: F401  (public here: a rig camera → official JSON)
from ..prediction import PixelSource
from . import osl_rig, ray_fan
from .rays import fit_camera

RIG_ROTATION = (math.pi / 2.0, 0.0, 0.0)
RAY_FAN_SAMPLES = 16      # the ray fan's rays along the longer side of the photo


_SESSION_RAY_MAPS: list[str] = []


def ray_map_directory() -> str | None:
    """Where a new exact rig's ray map goes: None (osl_rig's rule: next to the saved .blend) or, in
    an unsaved file, a folder of this session's own, so that two Blender sessions never share
    (and overwrite) a map of the same name; the map is packed either way."""
    if bpy.data.filepath:
        return None
    if not _SESSION_RAY_MAPS or not os.path.isdir(_SESSION_RAY_MAPS[0]):
        _SESSION_RAY_MAPS[:] = [tempfile.mkdtemp(prefix="unik3d_rays_")]
    return _SESSION_RAY_MAPS[0]


def check_supported(exact_rig: str) -> None:
    """Refuse an exact rig (ALWAYS) that this Blender cannot build (no CUSTOM cameras before
    4.5), before anything is built; AUTO then quietly stays parametric."""
    if exact_rig == "ALWAYS" and not compat.HAS_CUSTOM_CAMERA:
        raise AddonError("the exact camera rig needs Blender 4.5 or newer (custom OSL cameras); "
                         f"this is {bpy.app.version_string}: use exact rig auto or never")


def new_collection(name: str, scene: bpy.types.Scene, created: list) -> bpy.types.Collection:
    """A new collection under the scene's master collection; Blender makes the name unique."""
    coll = bpy.data.collections.new(name)
    created.append(coll)
    scene.collection.children.link(coll)
    return coll


def new_rig_empty(name: str, coll: bpy.types.Collection, created: list) -> bpy.types.Object:
    rig = bpy.data.objects.new(name, None)
    created.append(rig)
    rig.empty_display_type = "ARROWS"
    rig.empty_display_size = 0.25
    rig.rotation_mode = "XYZ"
    rig.rotation_euler = RIG_ROTATION
    # matrix_world is only recomputed on the next depsgraph update; set it now so that scripts
    # reading it right after building see the real placement.
    rig.matrix_world = Euler(RIG_ROTATION, "XYZ").to_matrix().to_4x4()
    coll.objects.link(rig)
    return rig


def attach(child: bpy.types.Object, rig: bpy.types.Object, coll: bpy.types.Collection) -> None:
    """Link `child` into the collection as a child of the rig with an identity local transform."""
    coll.objects.link(child)
    child.parent = rig
    child.matrix_parent_inverse.identity()
    child.location = (0.0, 0.0, 0.0)
    child.rotation_euler = (0.0, 0.0, 0.0)
    child.scale = (1.0, 1.0, 1.0)
    child.matrix_world = rig.matrix_world.copy()


def build_camera(pred: PixelSource, name: str, image: bpy.types.Image | None, created: list,
                 fit=None, exact_rig: str = "AUTO",
                 directory: str | os.PathLike | None = None) -> bpy.types.Object:
    """Camera fitted to the predicted rays, the photo as its background, FoV/residual recorded.

    `exact_rig` (AUTO, ALWAYS or NEVER, checked by the options) decides whether it becomes the
    exact OSL rig; its ray map
    goes to `directory` (default: `ray_map_directory()`) and is packed. A caller's stand-in `fit`
    that is not a `CameraFit` (only `apply`) is applied as it
    is: without a stored parametric fit there is nothing to fall back to, so no exact rig."""
    mode = exact_rig
    if fit is None:
        fit = fit_camera(pred.ray_field())
    if directory is None and mode != "NEVER":
        directory = ray_map_directory()
    data = bpy.data.cameras.new(name)
    created.append(data)
    before = set(bpy.data.images)
    try:
        if isinstance(fit, CameraFit):
            fit, exact = osl_rig.setup_camera(data, pred.ray_field(), fit, exact=mode, directory=directory,
                                              pack=True, net_rays=pred.net_rays,
                                              paddings=pred.paddings)
        else:
            fit.apply(data)
            exact = False
    finally:
        # The ray-map image (and shader text) are this build's too: removed again on failure.
        created.extend(img for img in bpy.data.images if img not in before)
    # Clipping that fits the scene: the nearest/farthest finite distances with some margin.
    span = pred.distance_range()
    if span is not None:
        data.clip_start = float(max(1e-3, min(0.1, 0.5 * span[0])))
        data.clip_end = float(max(100.0, 4.0 * span[1]))
    if image is not None:
        bg = data.background_images.new()
        bg.image = image
        bg.alpha = 1.0
        bg.display_depth = "BACK"
        data.show_background_images = True
    obj = bpy.data.objects.new(name, data)
    created.append(obj)
    hfov, vfov = pred.fov_deg()
    obj["unik3d_hfov_deg"] = float(hfov)
    obj["unik3d_vfov_deg"] = float(vfov)
    obj["unik3d_fit_kind"] = str(getattr(fit, "kind", ""))
    obj["unik3d_fit_residual_deg"] = float(getattr(fit, "residual_deg", float("nan")))
    data["unik3d_fit_kind"] = obj["unik3d_fit_kind"]
    obj["unik3d_exact_rig"] = bool(exact)
    return obj


def is_rig_camera(obj: Any) -> bool:
    """A camera object built by UniK3D (it carries the stored parametric fit)."""
    return (obj is not None and getattr(obj, "type", None) == "CAMERA"
            and bool(obj.data.get("unik3d_parametric")))


def _rig_camera(obj: Any) -> bpy.types.Object:
    if not is_rig_camera(obj):
        name = getattr(obj, "name", None)
        raise AddonError(f"{name!r} is not a UniK3D camera (reconstruct an image with the camera output)"
                         if name else "no UniK3D camera chosen")
    return obj


def rig_resolution(obj: Any) -> tuple[int, int]:
    """(W, H) a UniK3D camera was fitted at (the photo's size)."""
    stored = _rig_camera(obj).data.get("unik3d_parametric")
    w, h = json.loads(stored)["resolution"]
    return int(w), int(h)


def set_exact_rig(obj: Any, exact: bool) -> bpy.types.Object:
    """Switch a UniK3D camera object to its exact OSL rig (`exact`) or back to the parametric fit."""
    obj = _rig_camera(obj)
    if exact:
        if not compat.HAS_CUSTOM_CAMERA:
            raise AddonError("the exact camera rig needs Blender 4.5 or newer (custom OSL cameras)")
        if not obj.data.get("unik3d_ray_map_image"):
            # Only the parametric camera was built: the rays it would need are gone.
            raise AddonError(f"camera {obj.name!r} was built without the exact rig; reconstruct again "
                             "with Exact Rig set to Always")
        osl_rig.use_exact(obj.data)
    else:
        osl_rig.use_parametric(obj.data)
    obj["unik3d_exact_rig"] = bool(obj.data.get("unik3d_exact_rig", False))
    return obj


def build_ray_fan(pred: PixelSource, name: str, rig_obj: bpy.types.Object, coll: bpy.types.Collection,
                  created: list, samples: int = RAY_FAN_SAMPLES) -> bpy.types.Object:
    """The ray fan (a wire mesh of sampled predicted rays) out to the median distance, under the rig."""
    median = pred.distance_median()
    length = 1.0 if median is None else median
    rays = pred.values("rays", *ray_fan.fan_pixels(pred.height, pred.width, samples))
    obj = ray_fan.build_ray_fan(None, name=name, collection=coll, parent=rig_obj,
                                geometry=ray_fan.fan_from_grid(rays, length))
    created.extend((obj.data, obj))
    obj["unik3d_ray_fan_distance"] = length
    obj.matrix_world = rig_obj.matrix_world.copy()
    return obj


def set_render_size(scene: bpy.types.Scene, width: int, height: int) -> None:
    scene.render.resolution_x = int(width)
    scene.render.resolution_y = int(height)
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = 1.0
    scene.render.pixel_aspect_y = 1.0
