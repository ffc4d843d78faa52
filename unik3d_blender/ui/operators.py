"""Operators: Reconstruct Image, Check Worker, Download Weights.

Each one is a thin shell over plain functions: `execute()` runs synchronously (the bpy module and
scripts, where modal timers never fire), `invoke()` from the UI goes modal so Blender stays usable,
with progress in the status bar and Esc to cancel.
"""
from __future__ import annotations

import threading

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, PointerProperty, StringProperty
from bpy.types import Operator, PropertyGroup

from .. import choices
from ..errors import AddonError
from ..worker.client import check_worker
from ..worker.download import download_hub_weights
from ..worker.protocol import describe_hello
from . import job as jobs
from . import progress, settings

IMAGE_FILTER = "*" + ";*".join(jobs.IMAGE_EXTENSIONS)

SOURCES = (
    ('FILE', "File", "An image file on disk"),
    ('IMAGE', "Image", "An image already in this Blender file (packed or on disk)"),
)
CAMERAS = (
    ('NONE', "Predict", "Let UniK3D predict the camera"),
    ('SCENE', "Scene Camera", "Condition UniK3D on the rays of the scene's active camera"),
    ('JSON', "Camera File", 'Condition UniK3D on a camera JSON {"name", "params"}'),
)


def operator_exists(idname: str) -> bool:
    module, name = idname.split(".", 1)
    try:
        getattr(getattr(bpy.ops, module), name).get_rna_type()
    except (KeyError, AttributeError):
        return False
    return True


ALIGN_CHOICES = (('DEFAULT', "Preferences", "The placement chosen in the add-on's preferences"),
                 *choices.enum_items(choices.ALIGN))


# Shared between the operator and the sidebar's settings, so both offer the same choices; the
# sidebar's button copies every one of them onto the operator (panels.py), and `job.job_kwargs`
# turns them into the reconstruction's options.
def _reconstruct_props(owner_is_operator: bool) -> dict:
    skip = {'SKIP_SAVE'} if owner_is_operator else set()
    return {
        "source": EnumProperty(name="Source", items=SOURCES, default='FILE'),
        "filepath": StringProperty(name="Image File", subtype='FILE_PATH', options=skip),
        "image": StringProperty(name="Image", description="Name of an image in this file", options=skip),
        "camera": EnumProperty(name="Camera", items=CAMERAS, default='NONE'),
        "camera_json": StringProperty(name="Camera File", subtype='FILE_PATH'),
        **{f"use_{c.value}": BoolProperty(name=c.label, default=c.value in choices.DEFAULT_OUTPUTS,
                                          description=c.description) for c in choices.OUTPUTS},
        "exact_rig": EnumProperty(name="Exact Rig", items=choices.enum_items(choices.EXACT_RIG), default='AUTO',
                                  description="Whether the camera becomes a Cycles OSL camera that "
                                              "reproduces every predicted ray"),
        "align": EnumProperty(name="Align", items=ALIGN_CHOICES, default='DEFAULT',
                              description="Stand the rig on the floor found in the prediction, or keep "
                                          "it level"),
        "mesh_step": IntProperty(name="Mesh Step", min=0, max=64, default=0,
                                 description="Pixels between mesh vertices: 1 is full density, "
                                             "0 picks the finest step under 0.6 million vertices"),
    }


RECONSTRUCT_PROPS = tuple(_reconstruct_props(owner_is_operator=False))


class UNIK3D_PG_settings(PropertyGroup):
    """The sidebar's choices (on the window manager: not saved, never part of the scene)."""
    __annotations__ = _reconstruct_props(owner_is_operator=False)


PROPERTY_GROUPS = (UNIK3D_PG_settings,)


def register_properties() -> None:
    bpy.types.WindowManager.unik3d = PointerProperty(type=UNIK3D_PG_settings)


def unregister_properties() -> None:
    if hasattr(bpy.types.WindowManager, "unik3d"):
        del bpy.types.WindowManager.unik3d


def stop_workers() -> None:
    """Unload: cancel a running job and stop every worker process."""
    running = _RUNNING.get("job")
    if running is not None:
        running.cancel()
        _RUNNING["job"] = None
    from ..worker import client as worker_client
    worker_client.shutdown_all()
    jobs.clear_cache()


# The one reconstruction running in the UI (the worker answers one request at a time).
_RUNNING: dict = {"job": None}


def running_job():
    """The `reconstruct.ReconstructJob` the UI is running, or None."""
    return _RUNNING.get("job")


class UNIK3D_OT_reconstruct_image(Operator):
    """Reconstruct a photo as a metric mesh, point cloud and camera with UniK3D"""
    bl_idname = "unik3d.reconstruct_image"
    bl_label = "Reconstruct Image"
    bl_options = {'REGISTER', 'UNDO'}

    __annotations__ = {
        **_reconstruct_props(owner_is_operator=True),
        "filter_glob": StringProperty(default=IMAGE_FILTER, options={'HIDDEN'}),
        "resolution_level": IntProperty(
            name="Resolution Level", min=-1, max=9, default=-1,
            description="Network input size, 0 (fast) to 9 (detailed); -1 uses the preferences"),
        # Set by invoke(): run in the background with a modal timer rather than blocking.
        "run_modal": BoolProperty(default=False, options={'HIDDEN', 'SKIP_SAVE'}),
    }

    def draw(self, context) -> None:
        draw_reconstruct_options(self.layout, self, context, show_source=self.source == 'IMAGE')
        self.layout.prop(self, "resolution_level")

    def _kwargs(self, context) -> dict:
        return jobs.job_kwargs(context, self, resolution_level=self.resolution_level)

    def invoke(self, context, event):
        self.run_modal = not bpy.app.background
        if self.source == 'FILE' and not self.filepath:
            context.window_manager.fileselect_add(self)  # execute() runs when a file is chosen
            return {'RUNNING_MODAL'}
        return self.execute(context)

    def execute(self, context):
        modal, self.run_modal = self.run_modal, False  # a redo (Adjust Last Operation) runs inline
        try:
            kwargs = self._kwargs(context)
            if modal and context.window is not None:
                return self._start_modal(context, kwargs)
            created = self._run_blocking(kwargs)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self._report_done(created, context)
        return {'FINISHED'}

    # -- blocking: scripts, the bpy module, redo -----------------------------------------------------
    @staticmethod
    def _run_blocking(kwargs: dict) -> dict:
        from ..pipeline import reconstruct
        cached = jobs.cached_prediction(kwargs)
        if cached:
            return reconstruct.reconstruct_image(**dict(kwargs, prediction=cached, python=None))
        keep = jobs.cache_target() if jobs.cache_key(kwargs) is not None else None
        created = reconstruct.reconstruct_image(**kwargs, keep_prediction=keep)
        if keep:
            jobs.remember(kwargs, keep)
        return created

    # -- modal: the UI -----------------------------------------------------------------------------
    def _start_modal(self, context, kwargs: dict):
        from ..pipeline import reconstruct
        if running_job() is not None:
            raise AddonError("A UniK3D reconstruction is already running: wait for it, or press Esc")
        cached = jobs.cached_prediction(kwargs)
        if cached:
            kwargs = dict(kwargs, prediction=cached, python=None)
        keep = jobs.cache_target() if jobs.cache_key(kwargs) is not None and not cached else None
        job = reconstruct.ReconstructJob(**kwargs, keep_prediction=keep)  # checks every input
        job.start()
        self._job, self._kwargs_used, self._kept = job, kwargs, keep
        _RUNNING["job"] = job
        progress.begin(self, context)
        self._show_progress(context)
        return {'RUNNING_MODAL'}

    def _show_progress(self, context) -> None:
        text, fraction = jobs.status(self._job)
        progress.show(context, f"{text} ({fraction:.0%}), Esc to cancel", fraction)
        for area in context.screen.areas if context.screen else ():
            if area.type in {'VIEW_3D', 'IMAGE_EDITOR'}:
                area.tag_redraw()

    def _finish_modal(self, context) -> None:
        progress.end(self, context)
        if _RUNNING.get("job") is self._job:
            _RUNNING["job"] = None

    def modal(self, context, event):
        job = self._job
        if progress.is_escape(event):
            job.cancel()  # kills the worker; the next run starts a fresh one
            self._finish_modal(context)
            self.report({'WARNING'}, "UniK3D reconstruction cancelled")
            return {'CANCELLED'}
        if not progress.is_tick(self, event):
            return {'PASS_THROUGH'}
        state = job.poll()
        if state in {"loading", "predicting"}:
            self._show_progress(context)
            return {'PASS_THROUGH'}
        self._finish_modal(context)
        if state != "ready":
            self.report({'ERROR'}, job.error or f"UniK3D reconstruction {state}")
            return {'CANCELLED'}
        try:
            created = job.finish()
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        if self._kept:
            jobs.remember(self._kwargs_used, self._kept)
        self._report_done(created, context)
        return {'FINISHED'}  # bl_options UNDO: Blender pushes one undo step holding all new data

    def cancel(self, context) -> None:
        # Blender ends the modal run itself (another file loaded, window closed): stop the job.
        job = getattr(self, "_job", None)
        if job is not None:
            job.cancel()
            self._finish_modal(context)

    def _report_done(self, created: dict, context) -> None:
        from .show_result import show_result
        hint = show_result(created, context)
        collection = created.get("collection")
        where = f" in collection '{collection.name}'" if collection is not None else ""
        names = {"rays": "ray fan"}
        cam = created.get("camera")
        if cam is not None and cam.get("unik3d_exact_rig"):
            names["camera"] = "camera (exact rig)"
        kinds = ", ".join(names.get(k, k) for k in ("mesh", "points", "camera", "rays")
                          if created.get(k) is not None)
        if created.align_note:
            self.report({'INFO'}, f"UniK3D: {created.align_note}")
        self.report({'INFO'}, f"UniK3D: built {kinds or 'nothing'}{where}" + (f"; {hint}" if hint else ""))
        from ..pipeline.reconstruct import demo_note
        note = demo_note(created)
        if note:
            self.report({'WARNING'}, f"UniK3D {note}")
        if created.precision_note:
            self.report({'WARNING'}, f"UniK3D {created.precision_note}")


def draw_reconstruct_options(layout, props, context, show_source: bool = True) -> None:
    """The reconstruction choices, for the operator's redo panel and the sidebar."""
    if show_source:
        layout.row().prop(props, "source", expand=True)
        if props.source == 'FILE':
            layout.prop(props, "filepath", text="")
        else:
            layout.prop_search(props, "image", bpy.data, "images", text="")
    layout.prop(props, "camera")
    if props.camera == 'JSON':
        layout.prop(props, "camera_json", text="")
    elif props.camera == 'SCENE' and context.scene.camera is None:
        layout.label(text="The scene has no camera", icon='ERROR')
    row = layout.row(align=True)
    for output in choices.OUTPUTS:
        row.prop(props, f"use_{output.value}", toggle=True)
    sub = layout.row()
    sub.enabled = props.use_mesh
    sub.prop(props, "mesh_step")
    sub = layout.row()
    sub.enabled = props.use_camera
    sub.prop(props, "exact_rig")
    layout.prop(props, "align")


class UNIK3D_OT_check_worker(Operator):
    """Start the inference worker with the chosen Python and report its torch version and devices"""
    bl_idname = "unik3d.check_worker"
    bl_label = "Check Worker"
    bl_options = {'REGISTER', 'INTERNAL'}

    python: StringProperty(name="Python", subtype='FILE_PATH', options={'SKIP_SAVE'},
                           description="Interpreter to check (empty: the one in the preferences)")

    def execute(self, context):
        prefs = settings.addon_preferences(context)
        try:
            # Without a path: the preferences' choice (the managed runtime says what it lacks).
            python = bpy.path.abspath(self.python) if self.python else \
                settings.resolve_python(settings.get_settings(context))
            message = describe_hello(check_worker(python))
        except AddonError as exc:
            if prefs is not None:
                prefs.worker_status = str(exc)
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        if prefs is not None:
            prefs.worker_status = message
        self.report({'INFO'}, f"UniK3D worker OK: {message}")
        return {'FINISHED'}


class UNIK3D_OT_download_weights(Operator):
    """Download official UniK3D weights (CC BY-NC-SA 4.0, non-commercial) from Hugging Face"""
    bl_idname = "unik3d.download_weights"
    bl_label = "Download Weights"
    bl_options = {'REGISTER', 'INTERNAL'}

    variant: EnumProperty(name="Variant", items=choices.enum_items(choices.HUB_VARIANT), default="vits")

    @classmethod
    def description(cls, context, properties):
        if not bpy.app.online_access:
            return "Online access is off (Preferences > System > Network), so nothing can be downloaded"
        return cls.__doc__

    def _refuse_offline(self) -> bool:
        if bpy.app.online_access:
            return False
        self.report({'ERROR'}, "Online access is off (Preferences > System > Network): not downloading weights")
        return True

    def execute(self, context):
        if self._refuse_offline():
            return {'CANCELLED'}
        try:
            python = settings.resolve_python(settings.get_settings(context))
            path = download_hub_weights(self.variant, settings.weights_dir(create=True), python=python)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D weights downloaded to {path}")
        return {'FINISHED'}

    def invoke(self, context, event):
        if self._refuse_offline():
            return {'CANCELLED'}
        if bpy.app.background:
            return self.execute(context)
        self._fraction = 0.0
        self._stop = False
        self._error = ""
        self._path = None
        try:
            python = settings.resolve_python(settings.get_settings(context))
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        dest = settings.weights_dir(create=True)

        def work() -> None:
            try:
                self._path = download_hub_weights(self.variant, dest, lambda f: setattr(self, "_fraction", f),
                                                  lambda: self._stop, online=True, python=python)
            except AddonError as exc:
                self._error = str(exc)
        self._thread = threading.Thread(target=work, daemon=True)
        self._thread.start()
        progress.begin(self, context, 0.2)
        return {'RUNNING_MODAL'}

    def modal(self, context, event):
        if progress.is_escape(event):
            self._stop = True
        if not progress.is_tick(self, event):
            return {'PASS_THROUGH'}
        if self._thread.is_alive():
            progress.show(context, f"UniK3D: downloading {self.variant} weights ({self._fraction:.0%}), "
                                   "Esc to cancel", self._fraction)
            return {'PASS_THROUGH'}
        progress.end(self, context)
        if self._error:
            self.report({'ERROR'}, self._error)
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D weights downloaded to {self._path}")
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                area.tag_redraw()
        return {'FINISHED'}

    def cancel(self, context) -> None:
        self._stop = True
        progress.end(self, context)


CLASSES = (UNIK3D_OT_reconstruct_image, UNIK3D_OT_check_worker, UNIK3D_OT_download_weights)
