"""Operator `unik3d.write_farm_job` (Write Farm Job, in the strip panel): the active movie strip's
shot as a render-farm job, an Open Job Description bundle (farm/bundle.py) that Deadline Cloud
submits (`deadline bundle submit DIR`) and `openjd run` runs. A thin layer: the frames come from
the strip, the model and the interpreter from the preferences, the rest from the dialog.

The farm builds a standalone .blend in which timeline frame N shows video frame N (as the
command line does); following a tracked camera of this file therefore needs the strip to show
video frame N at frame N, which is checked.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty
from bpy.types import Operator

from .. import choices, compat
from ..errors import AddonError
from ..farm import bundle
from ..farm.frames import format_shot
from ..video import strip as video_strip
from . import settings


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip("._") or "shot"


class UNIK3D_OT_write_farm_job(Operator):
    """Write the active movie strip's shot as a render-farm job (an Open Job Description bundle
    for AWS Deadline Cloud or openjd): inference in chunks on nodes without Blender, then the
    shot's .blend"""
    bl_idname = "unik3d.write_farm_job"
    bl_label = "Write Farm Job"
    bl_options = {'REGISTER'}

    directory: StringProperty(name="Job Folder", subtype='DIR_PATH',
                              description="The job bundle's folder (new, empty, or a farm job written before)")
    filter_folder: BoolProperty(default=True, options={'HIDDEN', 'SKIP_SAVE'})
    output: StringProperty(name="Output .blend", subtype='FILE_PATH', default="",
                           description="The .blend the farm writes; empty: <strip name>_shot.blend beside this file")
    use_strip_range: BoolProperty(name="Strip Range", default=True, description="The frames the strip shows")
    frame_start: IntProperty(name="Start", default=1, description="First timeline frame")
    frame_end: IntProperty(name="End", default=250, description="Last timeline frame")
    step: IntProperty(name="Step", default=1, min=1, max=1000, description="Every n-th frame")
    chunk_size: IntProperty(name="Frames per Task", default=10, min=1, max=bundle.MAX_CHUNK,
                            description="How many frames one inference task predicts")
    resolution_level: IntProperty(name="Resolution Level", default=-1, min=-1, max=9,
                                  description="Network input size 0-9; -1 uses the preferences")
    device: StringProperty(name="Node Device", default="cuda",
                           description="Where the network runs on the farm: cpu, cuda, cuda:N or mps")
    lock_lens: BoolProperty(name="Lock Lens", default=False,
                            description="One lens for the whole shot, estimated once before the chunks")
    lens_samples: IntProperty(name="Lens Samples", default=5, min=1, max=50)
    stabilise: EnumProperty(name="Stabilise", default="off", items=choices.enum_items(choices.STABILISE))
    fuse_every: IntProperty(name="Fuse Every", default=0, min=0, max=1000,
                            description="Also fuse every n-th frame into one cloud; 0: no fused cloud")
    fuse_voxel: FloatProperty(name="Fuse Voxel", default=0.02, min=0.001, max=10.0, unit='LENGTH')
    along_camera: StringProperty(name="Along Camera", default="",
                                 description="A tracked camera of this file the shot follows (the "
                                             "saved file goes to the farm as the tracked .blend)")
    task_chunking: BoolProperty(name="Task Chunking", default=True,
                                description="Use Open Job Description's TASK_CHUNKING extension (off: "
                                            "a plain range of chunk starts, for schedulers without it)")
    runtime_python: StringProperty(name="Node Runtime", subtype='FILE_PATH', default="",
                                   description="The Python with torch on the inference nodes; empty: "
                                               "the interpreter the preferences use here")
    blender: StringProperty(name="Node Blender", subtype='FILE_PATH', default="",
                            description="Blender on the build node; empty: this Blender")

    @classmethod
    def poll(cls, context):
        scene = getattr(context, "scene", None)
        strip = compat.active_strip(scene) if scene is not None else None
        if strip is None or strip.type != "MOVIE":
            cls.poll_message_set("select a movie strip in the Sequencer")
            return False
        return True

    def draw(self, context) -> None:
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "output")
        layout.prop(self, "use_strip_range")
        row = layout.row(align=True)
        row.enabled = not self.use_strip_range
        row.prop(self, "frame_start")
        row.prop(self, "frame_end")
        for name in ("step", "chunk_size", "resolution_level", "device", "lock_lens"):
            layout.prop(self, name)
        sub = layout.row()
        sub.enabled = self.lock_lens
        sub.prop(self, "lens_samples")
        layout.prop(self, "stabilise")
        layout.prop(self, "fuse_every")
        sub = layout.row()
        sub.enabled = self.fuse_every > 0
        sub.prop(self, "fuse_voxel")
        layout.prop_search(self, "along_camera", context.scene, "objects")
        for name in ("task_chunking", "runtime_python", "blender"):
            layout.prop(self, name)

    def invoke(self, context, event):
        strip = compat.active_strip(context.scene)
        if strip is not None:
            self.frame_start = int(strip.frame_final_start)
            self.frame_end = int(strip.frame_final_end) - 1
            if bpy.data.filepath and not self.directory:
                self.directory = str(Path(bpy.data.filepath).parent / f"{_safe(strip.name)}_farm_job")
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def shot(self, context) -> bundle.FarmShot:
        """The job for the active strip, checked (AddonError names what is wrong)."""
        scene = context.scene
        strip = compat.active_strip(scene)
        if strip is None or strip.type != "MOVIE":
            raise AddonError("Write Farm Job takes a movie strip (the farm's nodes read movie files)")
        source = video_strip.from_strip(strip, scene)
        start = None if self.use_strip_range else self.frame_start
        end = None if self.use_strip_range else self.frame_end
        _, frames = source.frames(start, end, self.step)
        if self.output:
            output = bpy.path.abspath(self.output)
        elif bpy.data.filepath:
            output = str(Path(bpy.data.filepath).parent / f"{_safe(strip.name)}_shot.blend")
        else:
            raise AddonError("save the .blend first (the shot's .blend goes beside it) or choose the output .blend")
        along, tracked = None, None
        if self.along_camera:
            # (is_dirty only means something with a window: the bpy module always reports it.)
            if not bpy.data.filepath or (bpy.data.is_dirty and not bpy.app.background):
                raise AddonError("save the .blend first: the farm builds along the camera of the saved file")
            if source.offset != 0:
                raise AddonError(f"strip {strip.name!r} shows video frame N at timeline frame N{source.offset:+d}; "
                                 "the farm's shot keys frame N on frame N, so move the strip to match first")
            along, tracked = self.along_camera, bpy.data.filepath
        values = settings.get_settings(context)
        weights, allow_network = settings.resolve_weights(values)
        level = self.resolution_level if self.resolution_level >= 0 else int(values["resolution_level"])
        blender = bpy.path.abspath(self.blender) if self.blender else bpy.app.binary_path
        return bundle.FarmShot(
            video=str(source.video), frames=frames, step=self.step, output=output,
            cache_dir=str(Path(output).parent / f"{Path(str(source.video)).stem}_unik3d" / "predictions"),
            runtime_python=bpy.path.abspath(self.runtime_python) if self.runtime_python
            else settings.resolve_python(values),
            chunk_size=self.chunk_size, weights=weights, allow_network=allow_network,
            resolution_level=level, precision=values["precision"], device=self.device or "cpu",
            lock_lens=self.lock_lens, lens_samples=self.lens_samples,
            # The bpy module has no Blender executable: its own Python builds instead.
            blender=blender or None, blender_python=None if blender else sys.executable,
            task_chunking=self.task_chunking, stabilise=self.stabilise,
            open_blend=tracked, along_camera=along,
            fuse=self.fuse_every or None, fuse_voxel=self.fuse_voxel if self.fuse_every else None,
            command=f"Write Farm Job: strip {strip.name!r} of {bpy.data.filepath or 'an unsaved file'}")

    def execute(self, context):
        try:
            if not self.directory:
                raise AddonError("choose the job folder")
            shot = self.shot(context)
            template = bundle.write_bundle(bpy.path.abspath(self.directory), shot)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        tasks = -(-len(shot.frames) // shot.chunk_size)
        folder = os.path.dirname(template)
        self.report({'INFO'}, f"UniK3D: farm job for frames {format_shot(shot.frames, shot.step)} in {folder} "
                              f"({tasks} inference tasks, then the build → {shot.output}); submit it with "
                              f"deadline bundle submit {folder}")
        return {'FINISHED'}


CLASSES = (UNIK3D_OT_write_farm_job,)
