"""Operators on a UniK3D camera: switch it between the exact OSL rig and the parametric fit, and
export it as the official camera JSON. Thin shells over `rig.set_exact_rig` / `rig.write_camera_json`;
plus the `load_post` handler that points exact rigs at their ray map after a file is opened.
"""
from __future__ import annotations

import os
import sys

import bpy
from bpy.props import StringProperty
from bpy.types import Operator

from ..errors import AddonError


def active_rig_camera(context):
    """The active object when it is a UniK3D camera, else None."""
    from ..camera import rig
    obj = getattr(context, "active_object", None)
    return obj if rig.is_rig_camera(obj) else None


class _RigCameraOperator(Operator):
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context) -> bool:
        return active_rig_camera(context) is not None

    def _switch(self, context, exact: bool) -> set:
        from ..camera import rig
        obj = active_rig_camera(context)
        try:
            rig.set_exact_rig(obj, exact)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        what = "exact rig (Cycles only)" if exact else f"parametric {obj.data.get('unik3d_fit_kind', '')} camera"
        self.report({'INFO'}, f"{obj.name}: {what}")
        return {'FINISHED'}


class UNIK3D_OT_camera_use_exact(_RigCameraOperator):
    """Render this UniK3D camera with the exact rig: a Cycles OSL camera that reproduces every
    predicted ray (Blender 4.5 or newer)"""
    bl_idname = "unik3d.camera_use_exact"
    bl_label = "Use Exact Rig"

    def execute(self, context):
        return self._switch(context, True)


class UNIK3D_OT_camera_use_parametric(_RigCameraOperator):
    """Use the fitted parametric Blender camera (works in EEVEE, Workbench and older Blender)"""
    bl_idname = "unik3d.camera_use_parametric"
    bl_label = "Use Parametric Camera"

    def execute(self, context):
        return self._switch(context, False)


class UNIK3D_OT_export_camera_json(_RigCameraOperator):
    """Write this UniK3D camera as an official camera JSON {"name", "params"}, to condition the
    model on it later"""
    bl_idname = "unik3d.export_camera_json"
    bl_label = "Export Camera JSON"
    bl_options = {'REGISTER'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: StringProperty(default="*.json", options={'HIDDEN'})

    def invoke(self, context, event):
        if not self.filepath:
            obj = active_rig_camera(context)
            base = bpy.path.clean_name(obj.name) if obj is not None else "camera"
            folder = os.path.dirname(bpy.path.abspath(bpy.data.filepath)) if bpy.data.filepath else ""
            self.filepath = os.path.join(folder, base + ".json")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..camera import rig
        obj = active_rig_camera(context)
        if not self.filepath:
            self.report({'ERROR'}, "No file chosen for the camera JSON")
            return {'CANCELLED'}
        path = bpy.path.abspath(self.filepath)
        if not path.lower().endswith(".json"):
            path += ".json"
        try:
            err = rig.write_camera_json(obj, path)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Camera JSON written to {path} (worst error {err:.3f}°)")
        return {'FINISHED'}


def draw_camera_rig(layout, obj) -> None:
    """The sidebar's box for the active UniK3D camera."""
    data = obj.data
    exact = bool(data.get("unik3d_exact_rig"))
    box = layout.box()
    box.label(text=f"{obj.name}", icon='OUTLINER_OB_CAMERA')
    kind = data.get("unik3d_fit_kind", "?")
    residual = data.get("unik3d_fit_residual_deg", float("nan"))
    box.label(text=f"Fit: {kind}, mean error {residual:.3f}°")
    box.label(text="Exact rig (Cycles)" if exact else "Parametric camera",
              icon='CHECKMARK' if exact else 'CAMERA_DATA')
    row = box.row(align=True)
    sub = row.row(align=True)
    sub.enabled = not exact and bool(data.get("unik3d_ray_map_image"))
    sub.operator("unik3d.camera_use_exact", text="Exact")
    sub = row.row(align=True)
    sub.enabled = exact
    sub.operator("unik3d.camera_use_parametric", text="Parametric")
    box.operator("unik3d.export_camera_json", icon='EXPORT')


@bpy.app.handlers.persistent
def refresh_rigs_on_load(*_args) -> None:
    """After opening a file: write packed ray maps back where missing, re-point the rigs."""
    from ..camera import osl_rig
    try:
        osl_rig.refresh_rigs()
    except Exception as exc:  # a handler must never break opening a file
        print(f"UniK3D: could not refresh the exact camera rigs: {exc}", file=sys.stderr)


def _ours(handler) -> bool:
    # By name too: a reloaded add-on has a new function object for the same handler.
    return handler is refresh_rigs_on_load or (
        getattr(handler, "__name__", "") == refresh_rigs_on_load.__name__
        and getattr(handler, "__module__", "") == __name__)


def register_handlers() -> None:
    unregister_handlers()
    bpy.app.handlers.load_post.append(refresh_rigs_on_load)


def unregister_handlers() -> None:
    for handler in [h for h in bpy.app.handlers.load_post if _ours(h)]:
        bpy.app.handlers.load_post.remove(handler)


CLASSES = (UNIK3D_OT_camera_use_exact, UNIK3D_OT_camera_use_parametric, UNIK3D_OT_export_camera_json)
