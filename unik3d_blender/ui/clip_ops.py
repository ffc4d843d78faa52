"""Movie Clip Editor UI: operator `unik3d.scale_solve` (Scale Solve to Metres) and its panel.

A thin layer over `clip_scale.scale_solve`; registered with the video UI (`ui.CLASSES`)."""

import bpy
from bpy.props import BoolProperty, StringProperty
from bpy.types import Operator, Panel

from ..errors import AddonError


def _clip(context):
    return getattr(context, "edit_movieclip", None) or context.scene.active_clip


class UNIK3D_OT_scale_solve(Operator):
    """Scale the camera solve to metres from the distances UniK3D predicted for the same
    footage (tracks' bundles against the predicted distance along each marker's ray)"""
    bl_idname = "unik3d.scale_solve"
    bl_label = "Scale Solve to Metres"
    bl_options = {'REGISTER', 'UNDO'}

    shot: StringProperty(name="Shot", default="",
                         description="Shot collection to take the distances from (empty: the "
                                     "shot of the clip's movie)")
    measure_only: BoolProperty(name="Measure Only", default=False,
                               description="Report the factor and its spread, change nothing")

    @classmethod
    def poll(cls, context):
        return context.scene is not None and _clip(context) is not None

    def execute(self, context):
        from ..video.clip_scale import scale_solve
        meta = None
        if self.shot:
            coll = bpy.data.collections.get(self.shot)
            cache = coll.get("unik3d_video_cache") if coll is not None else None
            if not cache:
                self.report({'ERROR'}, f"{self.shot!r}: not a UniK3D shot collection")
                return {'CANCELLED'}
            from pathlib import Path
            meta = Path(cache).with_suffix(".json")
        try:
            report = scale_solve(_clip(context), context.scene, meta, apply=not self.measure_only)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, "UniK3D: " + report["message"])
        return {'FINISHED'}


class UNIK3D_PT_clip_scale(Panel):
    bl_label = "UniK3D"
    bl_idname = "UNIK3D_PT_clip_scale"
    bl_space_type = 'CLIP_EDITOR'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    def draw(self, context) -> None:
        layout = self.layout
        clip = _clip(context)
        obj = context.scene.camera
        if obj is not None and (obj.parent or obj).get("unik3d_solve_scale") is not None:
            target = obj.parent or obj
            layout.label(text=f"Scaled ×{target['unik3d_solve_scale']:.4g} "
                              f"(±{100 * target.get('unik3d_solve_scale_spread', 0):.1f} %)")
        layout.enabled = clip is not None
        layout.operator(UNIK3D_OT_scale_solve.bl_idname, icon='DRIVER_DISTANCE')


CLASSES = (UNIK3D_OT_scale_solve, UNIK3D_PT_clip_scale)
