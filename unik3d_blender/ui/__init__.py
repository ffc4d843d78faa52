"""Blender UI: preferences, operators, panels and menus over the plain functions of the add-on.

Other parts of the add-on plug their own operators in through `OPTIONAL_MODULES`: each is imported
if present and contributes a `CLASSES` tuple (registered after ours) and, optionally,
`register()`/`unregister()` for anything else (menu entries). The sidebar and menus show
"Reconstruct Strip" as soon as `unik3d.reconstruct_strip` is registered this way.
"""
from __future__ import annotations

import importlib
import sys

import bpy

from . import camera_ops, menus, operators, panels, preferences, runtime_ops

# Modules of other parts of the add-on that add UI, relative to this package.
OPTIONAL_MODULES: tuple[str, ...] = ("..video.ui", ".layout_ops")

_CLASSES = (
    *operators.PROPERTY_GROUPS,
    *preferences.CLASSES,
    *operators.CLASSES,
    *runtime_ops.CLASSES,
    *camera_ops.CLASSES,
    *panels.CLASSES,
)

_registered_optional: list = []


def _optional_modules() -> list:
    found = []
    for name in OPTIONAL_MODULES:
        try:
            found.append(importlib.import_module(name, __package__))
        except ModuleNotFoundError as exc:
            # A part that is not in this build is silent; a broken import inside one is reported.
            if not (exc.name and name.lstrip(".").split(".")[0] in exc.name):
                print(f"UniK3D: could not load {name.lstrip('.')}: {exc}", file=sys.stderr)
        except Exception as exc:  # a bug in an optional part must not stop the rest from loading
            print(f"UniK3D: could not load {name.lstrip('.')}: {exc}", file=sys.stderr)
    return found


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    operators.register_properties()
    camera_ops.register_handlers()  # exact rigs find their ray map in every file opened
    for module in _optional_modules():
        try:
            for cls in getattr(module, "CLASSES", ()):
                bpy.utils.register_class(cls)
            if hasattr(module, "register"):
                module.register()
            _registered_optional.append(module)
        except Exception as exc:
            print(f"UniK3D: could not register {module.__name__}: {exc}", file=sys.stderr)
    menus.register()


def unregister() -> None:
    menus.unregister()
    while _registered_optional:
        module = _registered_optional.pop()
        if hasattr(module, "unregister"):
            module.unregister()
        for cls in reversed(getattr(module, "CLASSES", ())):
            if getattr(cls, "is_registered", False):
                bpy.utils.unregister_class(cls)
    camera_ops.unregister_handlers()
    operators.unregister_properties()
    operators.stop_workers()
    runtime_ops.stop_install()
    for cls in reversed(_CLASSES):
        if getattr(cls, "is_registered", False):
            bpy.utils.unregister_class(cls)
