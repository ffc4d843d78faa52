"""Add-on preferences, and `get_settings()`: the same settings as a plain dict for headless code.

`get_settings()` works whether or not the add-on is registered or enabled (it falls back to the
defaults below), so scripts in the bpy module and operators read the settings the same way.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty
from bpy.types import AddonPreferences

from ..errors import AddonError

# Blender looks preferences up by the add-on's module name: `bl_ext.<repo>.unik3d` once installed as
# an extension, `unik3d` as a legacy add-on, `unik3d_blender` when that package is enabled directly.
# This module is `<root>.unik3d_blender.ui.preferences`, so strip our own two levels.
_UI_PACKAGE = __package__ or "unik3d_blender.ui"
_SUFFIX = ".unik3d_blender.ui"
ADDON_PACKAGE: str = _UI_PACKAGE[: -len(_SUFFIX)] if _UI_PACKAGE.endswith(_SUFFIX) else _UI_PACKAGE.rsplit(".", 1)[0]
IS_EXTENSION: bool = ADDON_PACKAGE.startswith("bl_ext.")

HUB_VARIANTS = (
    ("vits", "ViT-S", "Small: fastest, 142 MB download"),
    ("vitb", "ViT-B", "Base: 469 MB download"),
    ("vitl", "ViT-L", "Large: most accurate, 1.44 GB download"),
)
DEVICES = (
    ("cpu", "CPU", "Run the network on the CPU (works everywhere, slowest)"),
    ("cuda", "CUDA", "NVIDIA GPU through CUDA (needs a CUDA build of torch)"),
    ("mps", "Metal", "Apple GPU through Metal Performance Shaders"),
)
RUNTIME_MODES = (
    ("MANAGED", "Managed (recommended)", "An inference runtime (Python with torch) that the add-on installs, "
                                         "checks, updates and removes in its user folder"),
    ("CUSTOM", "Custom Interpreter", "A Python interpreter of your own that has torch"),
)
TORCH_CHOICES = (
    ("auto", "Auto", "The CUDA build matching your NVIDIA driver, else the CPU build (Metal on Apple silicon)"),
    ("cpu", "CPU", "The CPU build of torch (smallest download)"),
    ("cuda", "CUDA", "A CUDA build of torch for NVIDIA GPUs"),
)
PRECISIONS = (
    ("exact", "Exact", "Full fp32 precision on every device (the reference numbers)"),
    ("fast", "Fast", "bf16 on CPUs with AMX / AVX-512-BF16, fp16 on CUDA and Metal; slightly "
                     "different numbers. Runs exact, with a note, where the hardware lacks it"),
)
MODEL_SOURCES = (
    ("DEFAULT", "Bundled", "The demo model shipped inside the add-on (model/weights_demo), when present"),
    ("HUB", "Hugging Face", "Official UniK3D weights, downloaded once into this add-on's user folder"),
    ("LOCAL", "Local File", "A .safetensors/.bin/.pth file or a folder with config.json + model.safetensors"),
)

WEIGHTS_LICENCE = (
    "The official UniK3D weights are licensed CC BY-NC-SA 4.0:",
    "non-commercial use only, share-alike, with attribution to the authors.",
    "This add-on's own code is GPL-3.0-or-later; that does not change the weights' licence.",
)
WEIGHTS_LICENCE_URL = "https://creativecommons.org/licenses/by-nc-sa/4.0/"

DEFAULTS: dict[str, Any] = {
    "model_source": "DEFAULT",
    "hub_variant": "vits",
    "local_weights": "",
    "python": "",
    "runtime_mode": "MANAGED",
    "runtime_torch": "auto",
    "device": "cpu",
    "precision": "exact",
    "resolution_level": 9,
    "align": "AUTO",
}
# How a new rig is placed: standing on the floor found in the prediction, or level (layout.py).
ALIGNS = (('AUTO', "Auto", "Stand the rig on the floor when one is found, else keep it level"),
          ('FLOOR', "Floor", "Stand the rig on the floor found in the prediction (world Z = 0)"),
          ('LEVEL', "Level", "The camera level at the origin, looking along +Y"))


def hub_repo(variant: str) -> str:
    return f"lpiccinelli/unik3d-{variant}"


def default_python(runtime_dir: str | None = None) -> str:
    """Interpreter for the worker when no custom one is set ("" when there is none).

    $UNIK3D_PYTHON, else the managed runtime, else the one running this process when it has
    torch and is not Blender's bundled Python (the worker client decides)."""
    from .. import worker_client
    try:
        return worker_client.default_python(runtime_dir)
    except AddonError:
        return ""


def resolve_python(settings: dict[str, Any]) -> str:
    """The worker's interpreter for these settings, or AddonError saying what to do."""
    python = settings.get("python") or ""
    if not python:
        if settings.get("runtime_mode", "MANAGED") == "MANAGED":
            from .. import worker_client
            return worker_client.default_python(settings.get("runtime_dir"))  # raises what to do
        raise AddonError("No Python interpreter with torch is set: choose one in the UniK3D "
                         "preferences (Worker > Python) or set UNIK3D_PYTHON")
    if not os.path.exists(python):
        raise AddonError(f"Python interpreter not found: {python}")
    return python


def weights_dir(create: bool = False) -> str:
    """Folder for downloaded weights: the extension's user folder, or a user-resource fallback.

    Nothing is created unless asked, so enabling the add-on never leaves files behind.
    """
    override = os.environ.get("UNIK3D_WEIGHTS_DIR")
    if override:
        path = override
    elif IS_EXTENSION:
        path = bpy.utils.extension_path_user(ADDON_PACKAGE, path="weights", create=create)
    else:
        path = bpy.utils.user_resource('DATAFILES', path=os.path.join("unik3d", "weights"), create=create)
    if create and path:
        os.makedirs(path, exist_ok=True)
    return path


def hub_cache(variant: str) -> Path:
    """Where `download_weights` puts a hub variant (a snapshot folder `model.load` accepts)."""
    return Path(weights_dir()) / f"unik3d-{variant}"


def is_downloaded(variant: str) -> bool:
    folder = hub_cache(variant)
    return (folder / "config.json").is_file() and (folder / "model.safetensors").is_file()


def addon_preferences(context=None):
    """The registered preferences of this add-on, or None when it isn't enabled."""
    context = context or bpy.context
    addon = context.preferences.addons.get(ADDON_PACKAGE)
    return addon.preferences if addon is not None else None


def get_settings(context=None) -> dict[str, Any]:
    """The preferences as a plain dict; the defaults when the add-on isn't enabled.

    Keys: model_source, hub_variant, local_weights (absolute or ""), python (resolved; "" when
    none is usable), runtime_mode, runtime_torch, runtime_dir, device, precision,
    resolution_level, online_access, weights_dir.
    """
    values = dict(DEFAULTS)
    prefs = None
    try:
        prefs = addon_preferences(context)
    except (AttributeError, RuntimeError):  # no context in some startup paths
        prefs = None
    if prefs is not None:
        for key in DEFAULTS:
            values[key] = getattr(prefs, key)
    values["local_weights"] = bpy.path.abspath(values["local_weights"]) if values["local_weights"] else ""
    from ..runtime import environment
    values["runtime_dir"] = str(environment.default_runtime_dir())
    custom = bpy.path.abspath(values["python"]) if values["python"] else ""
    if values["runtime_mode"] == "CUSTOM" and custom:
        values["python"] = custom
    else:   # managed: the runtime (or, for developers, $UNIK3D_PYTHON / this Python with torch)
        values["python"] = default_python(values["runtime_dir"])
        # An interpreter saved before the managed runtime existed keeps working until a runtime
        # is installed, instead of Reconstruct suddenly asking for an install.
        if not values["python"] and custom and os.path.isfile(custom):
            values["python"] = custom
    values["online_access"] = bool(bpy.app.online_access)
    values["weights_dir"] = weights_dir()
    return values


def resolve_weights(settings: dict[str, Any]) -> tuple[str | None, bool]:
    """(weights for the worker's `load`, allow_network) for these settings, or AddonError.

    The worker never downloads: hub weights are used once `download_weights` has put them in
    `weights_dir()`, so allow_network is always False here (kept in the signature for scripts
    that pass a hub id themselves)."""
    source = settings["model_source"]
    if source == "LOCAL":
        path = settings["local_weights"]
        if not path:
            raise AddonError("No local weights chosen: set a weights file or folder in the UniK3D preferences")
        if not os.path.exists(path):
            raise AddonError(f"Weights not found: {path}")
        return path, False
    if source == "HUB":
        variant = settings["hub_variant"]
        if is_downloaded(variant):
            return str(hub_cache(variant)), False
        # Downloads go through "Download Weights" into our own folder (never a hidden cache),
        # so the user sees the size and the licence before anything is fetched.
        if not settings["online_access"]:
            raise AddonError(
                f"UniK3D {variant} weights are not downloaded and online access is off "
                "(Preferences > System > Network); allow it, or choose local weights")
        raise AddonError(f"UniK3D {variant} weights are not downloaded yet: use Download Weights "
                         "in the UniK3D panel or preferences")
    return None, False


class UNIK3D_AddonPreferences(AddonPreferences):
    bl_idname = ADDON_PACKAGE

    model_source: EnumProperty(name="Model", items=MODEL_SOURCES, default=DEFAULTS["model_source"])
    hub_variant: EnumProperty(name="Variant", items=HUB_VARIANTS, default=DEFAULTS["hub_variant"])
    local_weights: StringProperty(
        name="Weights", subtype='FILE_PATH', default=DEFAULTS["local_weights"],
        description="A .safetensors/.bin/.pth checkpoint, or a folder with config.json and model.safetensors")
    python: StringProperty(
        name="Python", subtype='FILE_PATH', default=DEFAULTS["python"],
        description="Interpreter with torch that runs the inference worker (empty: $UNIK3D_PYTHON or Blender's own)")
    runtime_mode: EnumProperty(name="Runtime", items=RUNTIME_MODES, default=DEFAULTS["runtime_mode"])
    runtime_torch: EnumProperty(name="Torch Build", items=TORCH_CHOICES, default=DEFAULTS["runtime_torch"])
    device: EnumProperty(name="Device", items=DEVICES, default=DEFAULTS["device"])
    precision: EnumProperty(name="Precision", items=PRECISIONS, default=DEFAULTS["precision"])
    resolution_level: IntProperty(
        name="Resolution Level", min=0, max=9, default=DEFAULTS["resolution_level"],
        description="Network input size: 0 is the smallest and fastest, 9 the most detailed")
    align: EnumProperty(name="Align", items=ALIGNS, default=DEFAULTS["align"],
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
            from .runtime_ops import draw_runtime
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
