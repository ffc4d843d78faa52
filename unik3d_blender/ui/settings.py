"""The add-on's settings as headless code and operators read them: `get_settings()` (the
preferences as a plain dict), the worker's interpreter and weights they resolve to, and where
downloaded weights live. The preferences panel itself is `preferences.py`.

`get_settings()` works whether or not the add-on is registered or enabled (it falls back to the
defaults below), so scripts in the bpy module and operators read the settings the same way.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import bpy

from ..errors import AddonError

# Blender looks preferences up by the add-on's module name: `bl_ext.<repo>.unik3d` once installed as
# an extension, `unik3d` as a legacy add-on, `unik3d_blender` when that package is enabled directly.
# This module is `<root>.unik3d_blender.ui.settings`, so strip our own two levels.
_UI_PACKAGE = __package__ or "unik3d_blender.ui"
_SUFFIX = ".unik3d_blender.ui"
ADDON_PACKAGE: str = _UI_PACKAGE[: -len(_SUFFIX)] if _UI_PACKAGE.endswith(_SUFFIX) else _UI_PACKAGE.rsplit(".", 1)[0]
IS_EXTENSION: bool = ADDON_PACKAGE.startswith("bl_ext.")

RUNTIME_MODES = (
    ("MANAGED", "Managed (recommended)", "An inference runtime (Python with torch) that the add-on installs, "
                                         "checks, updates and removes in its user folder"),
    ("CUSTOM", "Custom Interpreter", "A Python interpreter of your own that has torch"),
)
MODEL_SOURCES = (
    ("DEFAULT", "Bundled", "The demo model shipped inside the add-on (model/weights_demo), when present"),
    ("HUB", "Hugging Face", "Official UniK3D weights, downloaded once into this add-on's user folder"),
    ("LOCAL", "Local File", "A .safetensors/.bin/.pth file or a folder with config.json + model.safetensors"),
)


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


def default_python(runtime_dir: str | None = None) -> str:
    """Interpreter for the worker when no custom one is set ("" when there is none).

    $UNIK3D_PYTHON, else the managed runtime, else the one running this process when it has
    torch and is not Blender's bundled Python (the worker client decides)."""
    from ..worker import client as worker_client
    try:
        return worker_client.default_python(runtime_dir)
    except AddonError:
        return ""


def resolve_python(settings: dict[str, Any]) -> str:
    """The worker's interpreter for these settings, or AddonError saying what to do."""
    python = settings.get("python") or ""
    if not python:
        if settings.get("runtime_mode", "MANAGED") == "MANAGED":
            from ..worker import client as worker_client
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
    from ..worker.runtime import environment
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


