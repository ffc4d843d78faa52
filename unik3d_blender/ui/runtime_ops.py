"""The managed runtime in Blender: Install / Update / Repair / Remove, and the status line.

The work is `runtime.install.InstallJob` (the same job `--install-runtime` runs): from the UI it
goes modal, with phase, package and percent in the status bar and Esc or Cancel to stop it;
`execute()` (scripts, the bpy module) waits for it. Nothing is fetched unless Blender's
*Allow Online Access* is on.
"""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, StringProperty
from bpy.types import Operator

from ..errors import AddonError
from ..worker.runtime import environment
from ..worker.runtime.install import InstallJob
from . import progress, settings

ACTIONS = (
    ("INSTALL", "Install", "Create the runtime"),
    ("UPDATE", "Update", "Rebuild the runtime with this add-on's package versions"),
    ("REPAIR", "Repair", "Rebuild the runtime from scratch"),
)
OFFLINE = ("Online access is off (Preferences > System > Network): not installing the UniK3D "
           "runtime; allow it, or set a custom interpreter")

# The one install running in the UI, for the preferences' progress line and Cancel button.
_RUNNING: dict = {"job": None}
# Size on disk per (folder, marker time): walking the environment takes a moment, so once.
_SIZES: dict[tuple[str, str], int] = {}


def running_install() -> InstallJob | None:
    return _RUNNING.get("job")


def _after_install(context, job: InstallJob) -> str:
    """The worker's hello (run by the installer) as the preferences' worker line."""
    from .operators import describe_hello
    prefs = settings.addon_preferences(context)
    message = describe_hello(job.hello or {})
    if prefs is not None:
        prefs.worker_status = message
    return message


def _size_text(found: environment.RuntimeStatus) -> str:
    size = (found.marker or {}).get("size_bytes")
    if not isinstance(size, int):   # measured by the installer; walked here only once otherwise
        key = (str(found.folder), str((found.marker or {}).get("written")))
        if key not in _SIZES:
            _SIZES[key] = environment.disk_size(environment.env_dir(found.folder))
        size = _SIZES[key]
    return f"{size / 1e9:.2f} GB"


def draw_runtime(layout, prefs) -> None:
    """The Managed runtime part of the preferences' Worker box."""
    found = environment.status()
    job = running_install()
    col = layout.column(align=True)
    if job is not None and job.poll() == "running":
        col.label(text=job.status_line(), icon='TIME')
        col.operator("unik3d.runtime_cancel", icon='CANCEL')
        return
    icon = {"ready": 'CHECKMARK', "missing": 'INFO'}.get(found.state, 'ERROR')
    if found.ready:
        col.label(text=f"Installed: {found.message}", icon=icon)
        col.label(text=f"{_size_text(found)} in {found.folder}")
    elif found.state == "out_of_date":
        col.label(text="Runtime out of date — Update", icon=icon)
    elif found.state == "incomplete":
        col.label(text="Runtime incomplete (an install did not finish) — Repair", icon=icon)
    else:
        col.label(text="No runtime installed: Install it to run UniK3D (downloads about 1 GB)", icon=icon)
        col.label(text=f"Folder: {found.folder}")
    layout.prop(prefs, "runtime_torch")
    row = layout.row(align=True)
    row.enabled = bool(bpy.app.online_access)
    if found.state == "missing":
        row.operator("unik3d.runtime_install", text="Install Runtime", icon='IMPORT').action = "INSTALL"
    else:
        row.operator("unik3d.runtime_install", text="Update", icon='FILE_REFRESH').action = "UPDATE"
        row.operator("unik3d.runtime_install", text="Repair", icon='TOOL_SETTINGS').action = "REPAIR"
    row = layout.row(align=True)
    # Check starts the worker in the runtime and shows its hello (torch, devices) below.
    row.operator("unik3d.check_worker", text="Check", icon='CHECKMARK')
    if found.state != "missing":
        row.operator("unik3d.runtime_remove", icon='TRASH')
    if not bpy.app.online_access:
        col = layout.column(align=True)
        col.label(text="Online access is off, so the runtime can't be installed.", icon='ERROR')
        col.label(text="Allow it in Preferences > System > Network, or use a Custom Interpreter.")


class UNIK3D_OT_runtime_install(Operator):
    """Install, update or repair the UniK3D inference runtime (Python packages with torch) in the
    add-on's user folder"""
    bl_idname = "unik3d.runtime_install"
    bl_label = "Install Runtime"
    bl_options = {'REGISTER', 'INTERNAL'}

    action: EnumProperty(name="Action", items=ACTIONS, default="INSTALL")
    runtime_dir: StringProperty(name="Folder", subtype='DIR_PATH', options={'SKIP_SAVE'},
                                description="Where the runtime goes (empty: the add-on's user folder)")

    @classmethod
    def description(cls, context, properties):
        if not bpy.app.online_access:
            return "Online access is off (Preferences > System > Network), so nothing can be installed"
        return dict((a, d) for a, _, d in ACTIONS).get(properties.action, cls.__doc__)

    def _job(self, context) -> InstallJob:
        if running_install() is not None:
            raise AddonError("the UniK3D runtime is being installed already: wait for it, or Cancel")
        values = settings.get_settings(context)
        folder = bpy.path.abspath(self.runtime_dir) if self.runtime_dir else None
        # A worker still running from this runtime would keep its files open while they change.
        from ..worker import client as worker_client
        worker_client.shutdown_all()
        return InstallJob(folder, torch=values["runtime_torch"], online=bool(bpy.app.online_access))

    def _start(self, context):
        """The started install, or None after reporting why it could not start."""
        try:
            job = self._job(context)
            job.start()
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return None
        return job

    def execute(self, context):
        job = self._start(context)
        if job is None:
            return {'CANCELLED'}
        if job.wait() != "done":
            self.report({'ERROR'}, job.error or "UniK3D runtime install failed")
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D runtime ready: {_after_install(context, job)}")
        return {'FINISHED'}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        job = self._start(context)
        if job is None:
            return {'CANCELLED'}
        self._install = job
        _RUNNING["job"] = job
        progress.begin(self, context, 0.25)
        return {'RUNNING_MODAL'}

    def _end(self, context) -> None:
        progress.end(self, context)
        if _RUNNING.get("job") is getattr(self, "_install", None):
            _RUNNING["job"] = None
        for window in context.window_manager.windows:
            for area in window.screen.areas:
                area.tag_redraw()

    def modal(self, context, event):
        job = self._install
        if progress.is_escape(event):
            job.cancel()
        if not progress.is_tick(self, event):
            return {'PASS_THROUGH'}
        state = job.poll()
        if state == "running":
            progress.show(context, f"{job.status_line()}, Esc to cancel", job.fraction)
            for area in context.screen.areas if context.screen else ():
                if area.type == 'PREFERENCES':
                    area.tag_redraw()
            return {'PASS_THROUGH'}
        self._end(context)
        if state != "done":
            self.report({'WARNING' if state == "cancelled" else 'ERROR'}, job.error or state)
            return {'CANCELLED'}
        self.report({'INFO'}, f"UniK3D runtime ready: {_after_install(context, job)}")
        return {'FINISHED'}

    def cancel(self, context) -> None:
        job = getattr(self, "_install", None)
        if job is not None:
            job.cancel()
            job.wait(interval=0.1)
            self._end(context)


class UNIK3D_OT_runtime_cancel(Operator):
    """Stop the runtime install; nothing half-built is kept"""
    bl_idname = "unik3d.runtime_cancel"
    bl_label = "Cancel Install"
    bl_options = {'INTERNAL'}

    def execute(self, context):
        job = running_install()
        if job is not None:
            job.cancel()
        return {'FINISHED'}


class UNIK3D_OT_runtime_remove(Operator):
    """Delete the UniK3D inference runtime from the add-on's user folder (weights stay)"""
    bl_idname = "unik3d.runtime_remove"
    bl_label = "Remove Runtime"
    bl_options = {'REGISTER', 'INTERNAL'}

    runtime_dir: StringProperty(name="Folder", subtype='DIR_PATH', options={'SKIP_SAVE'})

    def invoke(self, context, event):
        return context.window_manager.invoke_confirm(self, event)

    def execute(self, context):
        if running_install() is not None:
            self.report({'ERROR'}, "the UniK3D runtime is being installed: Cancel that first")
            return {'CANCELLED'}
        from ..worker import client as worker_client
        worker_client.shutdown_all()   # a running worker holds the runtime's files
        folder = bpy.path.abspath(self.runtime_dir) if self.runtime_dir else None
        try:
            environment.remove_env(folder)
        except AddonError as exc:
            self.report({'ERROR'}, str(exc))
            return {'CANCELLED'}
        prefs = settings.addon_preferences(context)
        if prefs is not None:
            prefs.worker_status = ""
        self.report({'INFO'}, f"UniK3D runtime removed from {environment.resolve_dir(folder)}")
        return {'FINISHED'}


def stop_install() -> None:
    """Unregister: an install still running is cancelled (its half-built environment removed)."""
    job = _RUNNING.get("job")
    if job is not None:
        job.cancel()
        job.wait(interval=0.1)
        _RUNNING["job"] = None


CLASSES = (UNIK3D_OT_runtime_install, UNIK3D_OT_runtime_cancel, UNIK3D_OT_runtime_remove)
