"""Sidebar panels: the 3D View's "UniK3D" tab, and one in the Image Editor for the shown image."""
from __future__ import annotations

from bpy.types import Panel

from . import settings as addon_settings
from .camera_ops import active_rig_camera, draw_camera_rig
from .job import status
from .operators import RECONSTRUCT_PROPS, draw_reconstruct_options, running_job


def _draw_running(layout) -> bool:
    job = running_job()
    if job is None:
        return False
    text, fraction = status(job)
    box = layout.box()
    box.label(text=f"{text} ({fraction:.0%})", icon='TIME')
    box.label(text="Press Esc to cancel")
    return True


def _draw_no_runtime(layout) -> None:
    """No runtime to run the model in: say so, and offer the install right here."""
    import bpy

    from ..worker.runtime import environment
    found = environment.status()
    box = layout.box()
    box.label(text={"out_of_date": "The UniK3D runtime is out of date",
                    "incomplete": "The UniK3D runtime is incomplete"}.get(found.state,
                                                                          "No UniK3D runtime installed"),
              icon='ERROR')
    row = box.row()
    row.enabled = bool(bpy.app.online_access)
    action = "INSTALL" if found.state == "missing" else ("UPDATE" if found.state == "out_of_date" else "REPAIR")
    row.operator("unik3d.runtime_install", text=action.title() + " Runtime", icon='IMPORT').action = action
    if not bpy.app.online_access:
        box.label(text="Allow online access (Preferences > System > Network) first")


def _reconstruct_button(layout, settings, *, source: str, image: str = "") -> None:
    op = layout.operator("unik3d.reconstruct_image", icon='OUTLINER_OB_MESH')
    for key in RECONSTRUCT_PROPS:   # every choice the sidebar offers, as the operator's
        setattr(op, key, getattr(settings, key))
    op.source = source
    op.filepath = settings.filepath if source == 'FILE' else ""
    op.image = image


class UNIK3D_PT_reconstruct(Panel):
    bl_label = "Reconstruct"
    bl_idname = "UNIK3D_PT_reconstruct"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    def draw(self, context) -> None:
        layout = self.layout
        settings = context.window_manager.unik3d
        busy = _draw_running(layout)
        col = layout.column()
        col.enabled = not busy
        draw_reconstruct_options(col, settings, context)
        values = addon_settings.get_settings(context)
        if not values["python"] and values["runtime_mode"] == "MANAGED":
            _draw_no_runtime(col)
        col.label(text=f"Resolution level {values['resolution_level']}, {values['device'].upper()} "
                       "(see Preferences)")
        image = settings.image if settings.source == 'IMAGE' else ""
        _reconstruct_button(col, settings, source=settings.source, image=image)


class UNIK3D_PT_camera_rig(Panel):
    """The active UniK3D camera: exact rig or parametric, and its export."""
    bl_label = "Camera Rig"
    bl_idname = "UNIK3D_PT_camera_rig"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    @classmethod
    def poll(cls, context) -> bool:
        return active_rig_camera(context) is not None

    def draw(self, context) -> None:
        draw_camera_rig(self.layout, active_rig_camera(context))


class UNIK3D_PT_model(Panel):
    bl_label = "Model"
    bl_idname = "UNIK3D_PT_model"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "UniK3D"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context) -> None:
        layout = self.layout
        values = addon_settings.get_settings(context)
        prefs = addon_settings.addon_preferences(context)
        col = layout.column(align=True)
        if prefs is not None:
            col.prop(prefs, "model_source", text="")
            if prefs.model_source == 'HUB':
                col.prop(prefs, "hub_variant", text="")
            elif prefs.model_source == 'LOCAL':
                col.prop(prefs, "local_weights", text="")
        else:
            col.label(text=f"Model: {values['model_source'].title()}")
        if values["model_source"] == 'HUB':
            variant = values["hub_variant"]
            if addon_settings.is_downloaded(variant):
                col.label(text="Downloaded", icon='CHECKMARK')
            elif values["online_access"]:
                col.operator("unik3d.download_weights", icon='IMPORT').variant = variant
            else:
                col.label(text="Online access is off: can't download", icon='ERROR')
        layout.operator("unik3d.check_worker", icon='CONSOLE')
        if prefs is not None and prefs.worker_status:
            layout.label(text=prefs.worker_status)
        layout.label(text="Weights: CC BY-NC-SA 4.0, non-commercial", icon='INFO')


class UNIK3D_PT_image_editor(Panel):
    bl_label = "UniK3D"
    bl_idname = "UNIK3D_PT_image_editor"
    bl_space_type = 'IMAGE_EDITOR'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    def draw(self, context) -> None:
        layout = self.layout
        image = getattr(context.space_data, "image", None)
        busy = _draw_running(layout)
        if image is None:
            layout.label(text="Open an image to reconstruct it")
            return
        settings = context.window_manager.unik3d
        col = layout.column()
        col.enabled = not busy
        draw_reconstruct_options(col, settings, context, show_source=False)
        _reconstruct_button(col, settings, source='IMAGE', image=image.name)


CLASSES = (UNIK3D_PT_reconstruct, UNIK3D_PT_camera_rig, UNIK3D_PT_model, UNIK3D_PT_image_editor)
