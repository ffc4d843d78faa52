"""Layout operators and their sidebar panel: Set Floor from Selection, Set Scale from Two Points,
camera export (FBX, Alembic, USD), the scene export (USD, Alembic), compositing passes (EXR) and
ST-maps. Thin shells over `layout`, `camera_export` and
`stmap`; every failure is one line in the report and leaves the scene as it was."""
from __future__ import annotations

import os

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, StringProperty
from bpy.types import Operator, Panel

from .. import choices
from ..errors import AddonError


def _rig_of(obj):
    from ..layout import placement as layout
    try:
        return layout.rig_of(obj) if obj is not None else None
    except AddonError:
        return None


def _rig_camera(rig_obj):
    from ..camera import rig
    if rig_obj is None:
        return None
    return next((o for o in bpy.data.objects if o.parent == rig_obj and rig.is_rig_camera(o)), None)


class UNIK3D_OT_set_floor_from_selection(Operator):
    """Stand the UniK3D rig on the plane through the selected vertices (at least 3): that plane
    becomes world Z = 0, the camera keeps its heading"""
    bl_idname = "unik3d.set_floor_from_selection"
    bl_label = "Set Floor from Selection"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context) -> bool:
        obj = context.active_object
        return obj is not None and obj.type == 'MESH' and _rig_of(obj) is not None

    def execute(self, context):
        from ..layout import placement as layout
        obj = context.active_object
        try:
            if obj.mode == 'EDIT':
                obj.update_from_editmode()
            note = layout.set_floor_from_selection(obj)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D: {note}")
        return {'FINISHED'}


class UNIK3D_OT_set_scale_from_two_points(Operator):
    """Rescale the whole UniK3D rig about its camera so that the two selected vertices are the
    given distance apart (mesh, point cloud, camera clipping)"""
    bl_idname = "unik3d.set_scale_from_two_points"
    bl_label = "Set Scale from Two Points"
    bl_options = {'REGISTER', 'UNDO'}

    distance: FloatProperty(name="Real Distance", description="The true distance between the two points",
                            default=1.0, subtype='DISTANCE', unit='LENGTH')

    @classmethod
    def poll(cls, context) -> bool:
        obj = context.active_object
        return obj is not None and obj.type == 'MESH' and _rig_of(obj) is not None

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        from ..layout import placement as layout
        obj = context.active_object
        try:
            if obj.mode == 'EDIT':
                obj.update_from_editmode()
            factor = layout.set_scale_from_two_points(obj, self.distance)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D: rig scaled by {factor:.4g}")
        return {'FINISHED'}


class UNIK3D_OT_export_rig_camera(Operator):
    """Export the UniK3D camera (lens, film back, shift, placement; the keyed lens of a video
    shot) with Blender's FBX, Alembic or USD exporter"""
    bl_idname = "unik3d.export_rig_camera"
    bl_label = "Export Camera (FBX/ABC/USD)"
    bl_options = {'REGISTER'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: StringProperty(default="*.fbx;*.abc;*.usd;*.usda;*.usdc", options={'HIDDEN'})

    @classmethod
    def poll(cls, context) -> bool:
        return _rig_camera(_rig_of(context.active_object)) is not None

    def invoke(self, context, event):
        if not self.filepath:
            cam = _rig_camera(_rig_of(context.active_object))
            folder = os.path.dirname(bpy.path.abspath(bpy.data.filepath)) if bpy.data.filepath else ""
            self.filepath = os.path.join(folder, bpy.path.clean_name(cam.name) + ".fbx")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..camera import export as camera_export
        cam = _rig_camera(_rig_of(context.active_object))
        try:
            path = camera_export.check_target(bpy.path.abspath(self.filepath))
            camera_export.export_camera(cam, path, scene=context.scene)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D: camera exported to {path}")
        return {'FINISHED'}


class UNIK3D_OT_export_stmaps(Operator):
    """Write undistort and redistort ST-maps (32-bit float EXR) between the predicted lens and
    the fitted pinhole, for Nuke, Fusion or Resolve"""
    bl_idname = "unik3d.export_stmaps"
    bl_label = "Export ST-maps"
    bl_options = {'REGISTER'}

    directory: StringProperty(name="Folder", subtype='DIR_PATH', options={'SKIP_SAVE'})
    overscan: FloatProperty(name="Overscan", default=0.0, min=0.0, max=1.0, subtype='FACTOR',
                            description="Extra margin of the undistorted frame on each side, as a "
                                        "fraction of its size")

    @classmethod
    def poll(cls, context) -> bool:
        return _rig_camera(_rig_of(context.active_object)) is not None

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..camera import stmap_files
        cam = _rig_camera(_rig_of(context.active_object))
        try:
            folder = stmap_files.check_stmap_dir(bpy.path.abspath(self.directory))
            written = stmap_files.write_stmaps(cam, folder, overscan=self.overscan)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D: ST-maps written to {folder} ({len(written)} files)")
        return {'FINISHED'}


def _default_path(context, name: str, ext: str) -> str:
    folder = os.path.dirname(bpy.path.abspath(bpy.data.filepath)) if bpy.data.filepath else ""
    return os.path.join(folder, bpy.path.clean_name(name.removesuffix(" Rig")) + ext)


def _export_collection(context):
    """The reconstruction the active object belongs to (a photo's rig or a shot), or None."""
    from ..handoff import scene as scene_export
    obj = context.active_object
    rig_obj = _rig_of(obj)
    for candidate in ([rig_obj] if rig_obj is not None else []) + ([obj] if obj is not None else []):
        try:
            return scene_export.collection_of(candidate)
        except AddonError:
            continue
    return None


class UNIK3D_OT_write_passes(Operator):
    """Write the reconstruction's compositing passes as one EXR at the photo's size: RGBA, Z,
    distance, P (world position), N (world normal), confidence, and the camera as worldToCamera /
    worldToNDC (from the mesh as it stands: exact at mesh step 1)"""
    bl_idname = "unik3d.write_passes"
    bl_label = "Write Passes (EXR)"
    bl_options = {'REGISTER'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: StringProperty(default="*.exr", options={'HIDDEN'})
    half: BoolProperty(name="Half Float", default=False, description="16-bit floats instead of 32-bit")
    up_axis: EnumProperty(name="Up Axis", items=choices.enum_items(choices.UP_AXIS), default="Z",
                          description="The world's up in the P and N passes and the camera matrices")

    @classmethod
    def poll(cls, context) -> bool:
        return _rig_camera(_rig_of(context.active_object)) is not None

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = _default_path(context, _rig_of(context.active_object).name, "_passes.exr")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..handoff import photo
        rig_obj = _rig_of(context.active_object)
        try:
            path = photo.write_scene_passes(bpy.path.abspath(self.filepath), rig_obj,
                                            up_axis=self.up_axis, half=self.half)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D: passes written to {path}")
        return {'FINISHED'}


class UNIK3D_OT_export_scene(Operator):
    """Export the whole reconstruction (camera, mesh with the photo as texture, point cloud; a
    shot's animated camera and mesh) as USD or Alembic, in metres"""
    bl_idname = "unik3d.export_scene"
    bl_label = "Export Scene (USD/ABC)"
    bl_options = {'REGISTER'}

    filepath: StringProperty(name="File", subtype='FILE_PATH', options={'SKIP_SAVE'})
    filter_glob: StringProperty(default="*.usd;*.usda;*.usdc;*.abc", options={'HIDDEN'})
    up_axis: EnumProperty(name="Up Axis", items=choices.enum_items(choices.UP_AXIS), default="Z",
                          description="USD's up axis (Alembic is always Y up)")

    @classmethod
    def poll(cls, context) -> bool:
        return _export_collection(context) is not None

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = _default_path(context, _export_collection(context).name, ".usdc")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        from ..handoff import scene as scene_export
        collection = _export_collection(context)
        path = bpy.path.abspath(self.filepath)
        try:
            if collection is None:
                raise AddonError("select an object of a UniK3D reconstruction or shot")
            up = None if path.lower().endswith(".abc") else self.up_axis
            notes = scene_export.export_scene(path, collection, scene=context.scene, up_axis=up)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        for note in notes:
            self.report({'WARNING'} if "camera" in note else {'INFO'}, f"UniK3D: {note}")
        self.report({'INFO'}, f"UniK3D: scene exported to {path}")
        return {'FINISHED'}


class UNIK3D_OT_make_movie_clip(Operator):
    """Make a Movie Clip of the photo whose tracking camera carries the lens: focal length,
    principal point and the best of Blender's distortion models fitted to the predicted rays"""
    bl_idname = "unik3d.make_movie_clip"
    bl_label = "Make Movie Clip"
    bl_options = {'REGISTER', 'UNDO'}

    @classmethod
    def poll(cls, context) -> bool:
        return _rig_camera(_rig_of(context.active_object)) is not None

    def execute(self, context):
        from ..camera import movie_clip
        cam = _rig_camera(_rig_of(context.active_object))
        bg = cam.data.background_images[0].image if len(cam.data.background_images) else None
        path = bpy.path.abspath(bg.filepath) if bg is not None and bg.filepath else ""
        try:
            if not path or not os.path.isfile(path):
                raise AddonError("the photo is not a file on disk (packed or generated): save it as "
                                 "an image file first")
            line = movie_clip.clip_for_camera(cam, path)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'WARNING'} if line.startswith("skipped") else {'INFO'}, f"UniK3D movie clip: {line}")
        return {'FINISHED'}


class UNIK3D_PT_layout(Panel):
    """Layout tools for the active UniK3D reconstruction."""
    bl_label = "Layout"
    bl_idname = "UNIK3D_PT_layout"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    @classmethod
    def poll(cls, context) -> bool:
        return _rig_of(context.active_object) is not None

    def draw(self, context) -> None:
        col = self.layout.column()
        rig_obj = _rig_of(context.active_object)
        note = rig_obj.get("unik3d_align_note")
        if note:
            col.label(text=str(note)[:80], icon='INFO')
        if rig_obj.get("unik3d_scale", 1.0) != 1.0:
            col.label(text=f"Scale ×{rig_obj['unik3d_scale']:.4g}")
        sub = col.column(align=True)
        sub.enabled = context.mode == 'EDIT_MESH'
        sub.operator("unik3d.set_floor_from_selection", icon='VIEW_PERSPECTIVE')
        sub.operator("unik3d.set_scale_from_two_points", icon='DRIVER_DISTANCE')
        if context.mode != 'EDIT_MESH':
            col.label(text="Select vertices of the mesh in Edit Mode")
        col.separator()
        col.operator("unik3d.export_rig_camera", icon='EXPORT')
        col.operator("unik3d.export_scene", icon='SCENE_DATA')
        col.operator("unik3d.write_passes", icon='RENDERLAYERS')
        col.operator("unik3d.export_stmaps", icon='IMAGE_DATA')
        col.operator("unik3d.make_movie_clip", icon='TRACKER')


def _edit_menu(self, context) -> None:
    if _rig_of(context.active_object) is None:
        return
    self.layout.separator()
    self.layout.operator("unik3d.set_floor_from_selection")
    self.layout.operator_context = 'INVOKE_DEFAULT'
    self.layout.operator("unik3d.set_scale_from_two_points")


def register() -> None:
    menu = getattr(bpy.types, "VIEW3D_MT_edit_mesh_context_menu", None)
    if menu is not None:
        menu.append(_edit_menu)


def unregister() -> None:
    menu = getattr(bpy.types, "VIEW3D_MT_edit_mesh_context_menu", None)
    if menu is not None:
        menu.remove(_edit_menu)


CLASSES = (UNIK3D_OT_set_floor_from_selection, UNIK3D_OT_set_scale_from_two_points,
           UNIK3D_OT_export_rig_camera, UNIK3D_OT_export_stmaps, UNIK3D_OT_make_movie_clip,
           UNIK3D_OT_write_passes, UNIK3D_OT_export_scene,
           UNIK3D_PT_layout)
