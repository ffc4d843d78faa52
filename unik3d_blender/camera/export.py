"""The rig camera to FBX, Alembic or USD, through Blender's own exporters.

What a layout pipeline reads from a camera file: focal length, film back (sensor), shift (film
offset), the world transform (with the chosen align applied: the rig is placed before this runs)
and, for a video shot, the keyed lens over the scene's frame range. The camera is exported alone
(selection only); its world transform is baked in, since the rig empty is not exported.
A parametric camera only: the exact OSL rig has no equivalent in these formats.
"""
from __future__ import annotations

import os
from typing import TYPE_CHECKING

from .. import validate
from ..errors import AddonError
from ..files import write_replacing

if TYPE_CHECKING:
    import bpy

FORMATS = {".fbx": "fbx", ".abc": "abc", ".usd": "usd", ".usda": "usd", ".usdc": "usd", ".usdz": "usd"}


def export_format(path: str | os.PathLike) -> str:
    """"fbx" | "abc" | "usd" from the file's extension; AddonError naming the choices."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in FORMATS:
        raise AddonError(f"{os.fspath(path)}: camera export format by extension: .fbx, .abc, .usd, "
                         f".usda or .usdc (got {ext or 'none'})")
    return FORMATS[ext]


def check_target(path: str | os.PathLike) -> str:
    """The absolute path the export will write (a link followed to its file), refused in one line
    when the format is unknown or the file cannot really be written there: a missing folder, one
    that takes no new file (a read-only mount, /proc; a real write probe, since permissions say
    nothing for root), a folder, device or read-only file in its place."""
    export_format(path)
    return validate.check_output_file(path, "camera export")


def check_prediction(pred, exact_rig: str = "AUTO") -> None:
    """Before a build: refuse (one line) an export of a camera these formats cannot carry, decided
    as the build decides (the fitted lens, and whether the exact rig takes over): the same
    refusals as `export_camera`'s, known once the prediction is."""
    from .osl_rig import planned_camera
    kind, exact = planned_camera(pred.rays, exact_rig)
    if exact:
        raise AddonError("--export-camera: the photo's camera will use the exact OSL rig (its lens fits no "
                         "parametric camera closely), which FBX, Alembic and USD cannot carry: add "
                         "--exact-rig never to export the fitted camera")
    if kind is not None:
        from .stmap_files import NO_PINHOLE
        what = "a panorama, which no pinhole can show" if kind in NO_PINHOLE else \
            "a fisheye: undistort the plate with --stmap and export a pinhole camera"
        raise AddonError(f"--export-camera: the photo's camera is {kind}; FBX, Alembic and USD carry pinhole "
                         f"cameras only, and this one is {what}")


def _frame_range(obj: bpy.types.Object, scene: bpy.types.Scene) -> tuple[int, int, bool]:
    """(start, end, animated): the scene's range when the camera or its data is keyed."""
    animated = any(getattr(idb, "animation_data", None) is not None and idb.animation_data.action is not None
                   for idb in (obj, obj.data))
    return int(scene.frame_start), int(scene.frame_end), animated


def export_camera(obj: bpy.types.Object, path: str | os.PathLike, *, scene: bpy.types.Scene | None = None,
                  fmt: str | None = None) -> str:
    """Write camera object `obj` to `path` (format from `fmt` or the extension); returns the path.
    The selection and active object are restored afterwards; a failed export leaves no file."""
    if obj is None or getattr(obj, "type", None) != "CAMERA":
        raise AddonError(f"{getattr(obj, 'name', obj)!r} is not a camera object")
    if obj.data.type == "CUSTOM":
        raise AddonError(f"camera {obj.name!r} uses the exact OSL rig: switch it to the parametric "
                         "camera (Camera Rig panel) to export it")
    if obj.data.type == "PANO":
        # FBX would silently write it as a pinhole of the same focal length; Alembic and USD
        # drop it. Export the plate undistorted (ST-maps) with a pinhole camera instead.
        raise AddonError(f"camera {obj.name!r} is a {obj.data.get('unik3d_fit_kind', 'panoramic')} lens: "
                         "FBX, Alembic and USD carry pinhole cameras only (undistort the plate with the "
                         "ST-maps and export a pinhole camera)")
    kind = export_format("camera" + fmt if fmt and fmt.startswith(".") else path)
    path = check_target(path)
    import bpy  # here, so that the formats above are known before Blender loads (the command line)
    scene = scene or bpy.context.scene
    view_layer = bpy.context.view_layer
    view_layer.update()   # a collection linked just now is only in the view layer after a sync
    if view_layer.objects.get(obj.name) is None:
        raise AddonError(f"camera {obj.name!r} is not in the current view layer")
    before_sel = [o for o in view_layer.objects if o.select_get()]
    before_active = view_layer.objects.active
    start, end, animated = _frame_range(obj, scene)
    def write(tmp: str) -> None:
        if kind == "fbx":
            result = bpy.ops.export_scene.fbx(filepath=tmp, use_selection=True, object_types={'CAMERA'},
                                              bake_anim=animated, bake_anim_use_all_actions=False,
                                              bake_anim_use_nla_strips=False, bake_anim_step=1.0,
                                              bake_anim_simplify_factor=0.0, add_leaf_bones=False)
        elif kind == "abc":
            result = bpy.ops.wm.alembic_export(filepath=tmp, selected=True, start=start if animated else
                                               scene.frame_current, end=end if animated else scene.frame_current,
                                               flatten=True, as_background_job=False)
        else:
            result = bpy.ops.wm.usd_export(filepath=tmp, selected_objects_only=True,
                                           export_animation=animated, export_materials=False)
        if "FINISHED" not in result or not os.path.isfile(tmp) or not os.path.getsize(tmp):
            raise AddonError(f"{path}: Blender's {kind.upper()} exporter did not write the camera")

    try:
        for o in before_sel:
            o.select_set(False)
        obj.select_set(True)
        view_layer.objects.active = obj
        # The exporter writes beside the target, renamed only when it succeeded: one that fails
        # halfway leaves nothing that looks like a finished file.
        write_replacing(path, write, "the camera export", suffix=os.path.splitext(path)[1])
    except RuntimeError as exc:
        raise AddonError(f"{path}: camera export failed ({str(exc).strip().splitlines()[-1]})") from None
    finally:
        obj.select_set(False)
        for o in before_sel:
            if o.name in view_layer.objects:
                o.select_set(True)
        view_layer.objects.active = before_active
    return path
