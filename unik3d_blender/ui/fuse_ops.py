"""Operator `unik3d.fuse_shot` (Fuse Shot to One Cloud): a thin layer over
`shot_cloud.fuse_shot`; registered with the video UI (`ui.CLASSES`)."""

from pathlib import Path

import bpy
from bpy.props import BoolProperty, FloatProperty, IntProperty, StringProperty
from bpy.types import Operator

from ..errors import AddonError
from ..video import shot_cloud


def _shot_collection(context, name: str):
    if name:
        return bpy.data.collections.get(name)
    obj = context.active_object
    for coll in (obj.users_collection if obj is not None else ()):
        if coll.get("unik3d_video_cache"):
            return coll
    return next((c for c in bpy.data.collections if c.get("unik3d_video_cache")), None)


class UNIK3D_OT_fuse_shot(Operator):
    """Fuse every n-th frame of a reconstructed shot into one world-space point cloud (voxels of
    a metric size; places the frames disagree on, such as moving things, are dropped)"""
    bl_idname = "unik3d.fuse_shot"
    bl_label = "Fuse Shot to One Cloud"
    bl_options = {'REGISTER', 'UNDO'}

    shot: StringProperty(name="Shot", default="",
                         description="Shot collection (empty: the active object's shot)")
    every: IntProperty(name="Every", default=shot_cloud.DEFAULT_EVERY, min=1, max=1000,
                       description="Fuse every n-th reconstructed frame")
    voxel: FloatProperty(name="Voxel Size", default=shot_cloud.DEFAULT_VOXEL, min=0.001,
                         max=10.0, unit='LENGTH', description="Size of a fused point's cell")
    ply_path: StringProperty(name="PLY", subtype='FILE_PATH', default="",
                             description="Also write the cloud here (empty: no file)")
    use_mesh: BoolProperty(name="Mesh", default=False,
                           description="Also make a mesh of the fused surface (for a static set; "
                                       "places the frames see through are carved away)")
    mesh_voxel: FloatProperty(name="Mesh Voxel", default=0.0, min=0.0, max=10.0, unit='LENGTH',
                              description="Cell of the mesh (0: from how far apart a frame's rays "
                                          "land, never finer than the cloud's voxel)")

    @classmethod
    def poll(cls, context):
        return any(c.get("unik3d_video_cache") for c in bpy.data.collections)

    def invoke(self, context, event):
        # Settings first (a mesh and a PLY are choices an artist makes before a long fuse).
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        coll = _shot_collection(context, self.shot)
        if coll is None or not coll.get("unik3d_video_cache"):
            self.report({'ERROR'}, f"{self.shot or 'active object'}: not a UniK3D shot")
            return {'CANCELLED'}
        meta = Path(coll["unik3d_video_cache"]).with_suffix(".json")
        ply = bpy.path.abspath(self.ply_path) if self.ply_path else None
        wm = context.window_manager
        # Two passes over the chosen frames: the mouse-cursor progress counts both.
        wm.progress_begin(0, 2 * max(1, int(coll.get("unik3d_frames_done", 1))))
        done = [0]

        def on_frame(_stage: str, _index: int) -> None:
            done[0] += 1
            wm.progress_update(done[0] * self.every)

        try:
            out = shot_cloud.fuse_shot(meta, context.scene, every=self.every, voxel=self.voxel,
                                       ply_path=ply, mesh=self.use_mesh,
                                       mesh_voxel=self.mesh_voxel or None, on_frame=on_frame)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        finally:
            wm.progress_end()
        self.report({'INFO'}, f"UniK3D: {out['points']} points from {out['frames']} frames "
                              f"({out['dropped']} voxels dropped as inconsistent)"
                              + (f"; mesh of {len(out['mesh'].data.polygons)} faces at "
                                 f"{out['mesh_voxel']:.3f} m" if out["mesh"] is not None else "")
                              + (f"; {out['ply']}" if out["ply"] else ""))
        return {'FINISHED'}


CLASSES = (UNIK3D_OT_fuse_shot,)
