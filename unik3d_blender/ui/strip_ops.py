"""UI of the video part: operator `unik3d.reconstruct_strip` and its panels.

`execute()` runs the whole strip synchronously (the bpy module and `blender -b`, where modal timers
never fire); `invoke()` from the UI asks for the options, then runs modal: the worker streams
frames while a timer ingests them, the status bar shows frames done / total and time left, and
Esc kills the worker at once (the frames done stay valid; running again resumes).

The add-on's UI registers `CLASSES` and calls `register()`; `register()` also works alone (it
registers whatever is not registered yet), as does `unregister()`.
"""

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
from bpy.types import Operator, Panel

from .. import choices, compat
from ..errors import AddonError
from ..video.options import ShotOptions
from . import clip_ops as clip_ui
from . import farm_ops
from . import fuse_ops as fuse_ui
from . import progress, settings

# The one strip run the UI is doing (the worker answers one request at a time).
_RUNNING: dict = {"op": None, "status": ""}


def _preference_options(context) -> ShotOptions:
    """The worker and model the add-on's preferences choose, as shot options."""
    values = settings.get_settings(context)
    weights, allow_network = settings.resolve_weights(values)
    return ShotOptions(python=settings.resolve_python(values), weights=weights, allow_network=allow_network,
                       device=values["device"], precision=values["precision"],
                       resolution_level=int(values["resolution_level"]))


def _strip_poll(context) -> bool:
    scene = getattr(context, "scene", None)
    if scene is None:
        return False
    strip = compat.active_strip(scene)
    return strip is not None and strip.type in {"MOVIE", "IMAGE"}


class UNIK3D_OT_reconstruct_strip(Operator):
    """Reconstruct every frame of the active movie or image strip as animated 3D (UniK3D)"""
    bl_idname = "unik3d.reconstruct_strip"
    bl_label = "Reconstruct Strip"
    bl_options = {'REGISTER'}

    use_strip_range: BoolProperty(name="Strip Range", default=True,
                                  description="Reconstruct the frames the strip shows")
    frame_start: IntProperty(name="Start", default=1, description="First timeline frame")
    frame_end: IntProperty(name="End", default=250, description="Last timeline frame")
    step: IntProperty(name="Step", default=1, min=1, max=1000,
                      description="Reconstruct every n-th frame (in between is interpolated)")
    resolution_level: IntProperty(name="Resolution Level", default=-1, min=-1, max=9,
                                  description="Network input size 0-9; -1 uses the preferences")
    use_mesh: BoolProperty(name="Mesh", default=True)
    use_points: BoolProperty(name="Point Cloud", default=True)
    use_camera: BoolProperty(name="Camera", default=True)
    lock_lens: BoolProperty(
        name="Lock Lens", default=False,
        description="Estimate one lens from frames sampled across the range and condition every "
                    "frame on it (steadier geometry); off: the lens is keyed per frame")
    lens_samples: IntProperty(name="Lens Samples", default=5, min=1, max=50)
    cache_dir: StringProperty(name="Cache Folder", subtype='DIR_PATH', default="",
                              description="Where the frame cache goes; empty: next to the .blend")
    density: EnumProperty(name="Density", default="120000", items=[
        ("30000", "Low", "About 30k vertices per frame"),
        ("120000", "Medium", "About 120k vertices per frame"),
        ("500000", "High", "About 500k vertices per frame (large cache)"),
    ])
    along_camera: StringProperty(
        name="Along Camera", default="",
        description="An animated (tracked) camera the shot follows, so each frame's geometry lands "
                    "in world space; empty: a static rig")
    stabilise: EnumProperty(name="Stabilise", default="off", items=choices.enum_items(choices.STABILISE))
    run_modal: BoolProperty(default=False, options={'HIDDEN', 'SKIP_SAVE'})

    @classmethod
    def poll(cls, context):
        if _RUNNING["op"] is not None:
            cls.poll_message_set("a strip reconstruction is already running")
            return False
        if not _strip_poll(context):
            cls.poll_message_set("select a movie or image strip in the Sequencer")
            return False
        return True

    def draw(self, context) -> None:
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "use_strip_range")
        row = layout.row(align=True)
        row.enabled = not self.use_strip_range
        row.prop(self, "frame_start")
        row.prop(self, "frame_end")
        layout.prop(self, "step")
        layout.prop(self, "resolution_level")
        layout.prop(self, "density")
        col = layout.column(heading="Outputs")
        col.prop(self, "use_mesh")
        col.prop(self, "use_points")
        col.prop(self, "use_camera")
        layout.prop(self, "lock_lens")
        sub = layout.row()
        sub.enabled = self.lock_lens
        sub.prop(self, "lens_samples")
        layout.prop(self, "cache_dir")
        layout.prop_search(self, "along_camera", context.scene, "objects")
        layout.prop(self, "stabilise")

    def _job(self, context):
        from ..video.reconstruct import make_strip_job
        outputs = tuple(o for o, on in (("mesh", self.use_mesh), ("points", self.use_points),
                                        ("camera", self.use_camera)) if on)
        if not outputs:
            raise AddonError("choose at least one output (mesh, point cloud or camera)")
        options = _preference_options(context)
        options = ShotOptions.make(
            options, resolution_level=self.resolution_level if self.resolution_level >= 0 else options.resolution_level,
            step=self.step, outputs=outputs, lock_lens=self.lock_lens, lens_samples=self.lens_samples,
            cache_dir=self.cache_dir or None, max_vertices=int(self.density),
            along_camera=self.along_camera or None, stabilise=self.stabilise)
        start = None if self.use_strip_range else self.frame_start
        end = None if self.use_strip_range else self.frame_end
        return make_strip_job(None, context.scene, frame_start=start, frame_end=end, options=options), options

    def invoke(self, context, event):
        strip = compat.active_strip(context.scene)
        if strip is not None and strip.type in {"MOVIE", "IMAGE"}:
            self.frame_start = int(strip.frame_final_start)
            self.frame_end = int(strip.frame_final_end) - 1
        self.run_modal = not bpy.app.background
        return context.window_manager.invoke_props_dialog(self, width=360)

    def execute(self, context):
        modal, self.run_modal = self.run_modal, False
        try:
            job, options = self._job(context)
            if modal and context.window is not None:
                return self._start_modal(context, job, options)
            from ..video.reconstruct import worker_runner
            from ..video.shot import run
            summary = run(job, worker_runner(options))
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self._report(summary)
        return {'FINISHED'}

    def _report(self, summary: dict) -> None:
        from ..video.shot import lens_note
        self.report({'INFO'}, f"UniK3D: {summary['done']}/{summary['total']} frames in "
                              f"{summary['cache']}{lens_note(summary)}")

    # -- modal --------------------------------------------------------------------------------
    def _start_modal(self, context, job, options):
        from .strip_run import StripRun
        run = StripRun(job, options.python, options.load_settings)
        if run.start():
            self._report(run.summary)
            return {'FINISHED'}
        self._run = run
        _RUNNING["op"] = self
        progress.begin(self, context)
        self._status(context)
        return {'RUNNING_MODAL'}

    def _status(self, context) -> None:
        text = self._run.status() + " — Esc to cancel"
        _RUNNING["status"] = text
        progress.show(context, text, self._run.fraction())

    def _end(self, context) -> None:
        progress.end(self, context)
        _RUNNING["op"] = None
        _RUNNING["status"] = ""

    def _kill(self) -> None:
        run = getattr(self, "_run", None)
        if run is not None:
            run.cancel()

    def modal(self, context, event):
        run = self._run
        if progress.is_escape(event):
            run.cancel()
            self._end(context)
            self.report({'WARNING'}, f"UniK3D: cancelled at {run.job.done}/{run.job.total} frames; "
                                     "the frames done play back, run again to resume")
            return {'CANCELLED'}
        if not progress.is_tick(self, event):
            return {'PASS_THROUGH'}
        try:
            finished = run.step()
        except AddonError as exc:
            self._end(context)
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        if finished:
            self._end(context)
            self._report(run.summary)
            return {'FINISHED'}
        self._status(context)
        return {'RUNNING_MODAL'}

    def cancel(self, context) -> None:
        # Blender ends the modal run itself (file loaded, window closed): stop the worker.
        self._kill()
        self._end(context)


def _draw_strip_box(layout, context) -> None:
    scene = context.scene
    strip = compat.active_strip(scene)
    if _RUNNING["op"] is not None:
        layout.label(text=_RUNNING["status"] or "UniK3D: running…", icon='TIME')
        return
    if strip is None or strip.type not in {"MOVIE", "IMAGE"}:
        layout.label(text="Select a movie or image strip", icon='INFO')
    else:
        layout.label(text=f"{strip.name}: frames {int(strip.frame_final_start)}-"
                          f"{int(strip.frame_final_end) - 1}", icon='SEQUENCE')
    layout.operator(UNIK3D_OT_reconstruct_strip.bl_idname, icon='SEQUENCE')
    layout.operator(fuse_ui.UNIK3D_OT_fuse_shot.bl_idname, icon='OUTLINER_DATA_POINTCLOUD')
    layout.operator("unik3d.export_scene", icon='SCENE_DATA')
    layout.operator(farm_ops.UNIK3D_OT_write_farm_job.bl_idname, icon='NETWORK_DRIVE')


class UNIK3D_PT_strip_sequencer(Panel):
    bl_label = "UniK3D"
    bl_idname = "UNIK3D_PT_strip_sequencer"
    bl_space_type = 'SEQUENCE_EDITOR'
    bl_region_type = 'UI'
    bl_category = "UniK3D"

    def draw(self, context) -> None:
        _draw_strip_box(self.layout, context)


class UNIK3D_PT_strip_view3d(Panel):
    bl_label = "Video Strip"
    bl_idname = "UNIK3D_PT_strip_view3d"
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = "UniK3D"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context) -> None:
        _draw_strip_box(self.layout, context)


CLASSES = (UNIK3D_OT_reconstruct_strip, UNIK3D_PT_strip_sequencer, UNIK3D_PT_strip_view3d,
           *clip_ui.CLASSES, *fuse_ui.CLASSES, *farm_ops.CLASSES)


# The Sequencer's Strip menu entry is ui/menus.py's: it shows once this operator is registered.
def register() -> None:
    for cls in CLASSES:
        if not getattr(cls, "is_registered", False):
            bpy.utils.register_class(cls)


def unregister() -> None:
    op = _RUNNING.get("op")
    if op is not None:
        op._kill()
        _RUNNING["op"] = None
    for cls in reversed(CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
