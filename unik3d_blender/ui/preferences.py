"""The add-on's preferences panel: model, worker (runtime or interpreter), device, precision,
resolution and placement. Headless code reads the same values through `settings.get_settings()`.
"""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty
from bpy.types import AddonPreferences

from .. import choices
from ..worker.download import WEIGHTS_LICENCE, WEIGHTS_LICENCE_URL
from .runtime_ops import draw_runtime
from .settings import (
    ADDON_PACKAGE,
    DEFAULTS,
    MODEL_SOURCES,
    RUNTIME_MODES,
    default_python,
    hub_cache,
    is_downloaded,
    weights_dir,
)


class UNIK3D_AddonPreferences(AddonPreferences):
    bl_idname = ADDON_PACKAGE

    model_source: EnumProperty(name="Model", items=MODEL_SOURCES, default=DEFAULTS["model_source"])
    hub_variant: EnumProperty(name="Variant", items=choices.enum_items(choices.HUB_VARIANT),
                              default=DEFAULTS["hub_variant"])
    local_weights: StringProperty(
        name="Weights", subtype='FILE_PATH', default=DEFAULTS["local_weights"],
        description="A .safetensors/.bin/.pth checkpoint, or a folder with config.json and model.safetensors")
    python: StringProperty(
        name="Python", subtype='FILE_PATH', default=DEFAULTS["python"],
        description="Interpreter with torch that runs the inference worker (empty: $UNIK3D_PYTHON or Blender's own)")
    runtime_mode: EnumProperty(name="Runtime", items=RUNTIME_MODES, default=DEFAULTS["runtime_mode"])
    runtime_torch: EnumProperty(name="Torch Build", items=choices.enum_items(choices.TORCH_BUILD),
                                default=DEFAULTS["runtime_torch"])
    device: EnumProperty(name="Device", items=choices.enum_items(choices.DEVICE), default=DEFAULTS["device"])
    precision: EnumProperty(name="Precision", items=choices.enum_items(choices.PRECISION),
                            default=DEFAULTS["precision"])
    resolution_level: IntProperty(
        name="Resolution Level", min=0, max=9, default=DEFAULTS["resolution_level"],
        description="Network input size: 0 is the smallest and fastest, 9 the most detailed")
    align: EnumProperty(name="Align", items=choices.enum_items(choices.ALIGN), default=DEFAULTS["align"],
                        description="The default placement of new reconstructions")
    # Filled by "Check": what the worker said, shown under the interpreter.
    worker_status: StringProperty(name="Worker", default="", options={'SKIP_SAVE'})

    def draw(self, context) -> None:
        layout = self.layout
        draw_licence(layout)

        box = layout.box()
        box.label(text="Model", icon='OUTLINER_DATA_MESH')
        box.row().prop(self, "model_source", expand=True)
        if self.model_source == "HUB":
            box.row().prop(self, "hub_variant", expand=True)
            if is_downloaded(self.hub_variant):
                box.label(text=f"Downloaded: {hub_cache(self.hub_variant)}", icon='CHECKMARK')
            elif bpy.app.online_access:
                box.operator("unik3d.download_weights", icon='IMPORT').variant = self.hub_variant
            else:
                col = box.column(align=True)
                col.label(text="Online access is off, so weights can't be downloaded.", icon='ERROR')
                col.label(text="Allow it in Preferences > System > Network, or choose a local file.")
        elif self.model_source == "LOCAL":
            box.prop(self, "local_weights")
        box.label(text=f"Weights folder: {weights_dir() or 'unavailable'}")

        box = layout.box()
        box.label(text="Worker", icon='CONSOLE')
        box.row().prop(self, "runtime_mode", expand=True)
        if self.runtime_mode == "MANAGED":
            draw_runtime(box, self)
        else:
            row = box.row(align=True)
            row.prop(self, "python")
            row.operator("unik3d.check_worker", text="Check")
            if not self.python:
                guess = default_python()
                box.label(text=f"Using {guess}" if guess else "Set an interpreter that has torch",
                          icon='NONE' if guess else 'ERROR')
        if self.worker_status:
            box.label(text=self.worker_status, icon='INFO')
        box.prop(self, "device")
        box.prop(self, "precision")
        box.prop(self, "resolution_level")
        layout.prop(self, "align")


def draw_licence(layout) -> None:
    box = layout.box()
    col = box.column(align=True)
    col.label(text="Weights licence: CC BY-NC-SA 4.0 (non-commercial)", icon='ERROR')
    for line in WEIGHTS_LICENCE:
        col.label(text=line)
    box.operator("wm.url_open", text="Read the licence", icon='URL').url = WEIGHTS_LICENCE_URL


CLASSES = (UNIK3D_AddonPreferences,)
