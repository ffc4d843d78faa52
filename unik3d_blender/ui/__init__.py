"""Blender UI: preferences, operators, panels and menus over the plain functions of the add-on.

Other parts of the add-on plug their own operators in through `PART_MODULES`: each contributes a
`CLASSES` tuple (registered after ours) and, optionally, `register()`/`unregister()` for anything
else (menu entries). A part that fails to import or register is reported and left out, so the
rest of the add-on still loads. The sidebar and menus show "Reconstruct Strip" as soon as
`unik3d.reconstruct_strip` is registered this way.
"""
from __future__ import annotations

import importlib
import sys

import bpy

from . import camera_ops, menus, operators, panels, preferences, runtime_ops

# Modules of other parts of the add-on that add UI, relative to this package; imported when the
# add-on registers (they import this package's modules themselves).
PART_MODULES: tuple[str, ...] = (".strip_ops", ".layout_ops")

_CLASSES = (
    *operators.PROPERTY_GROUPS,
    *preferences.CLASSES,
    *operators.CLASSES,
    *runtime_ops.CLASSES,
    *camera_ops.CLASSES,
    *panels.CLASSES,
)

_registered_parts: list = []


def _part_modules() -> list:
    found = []
    for name in PART_MODULES:
        try:
            found.append(importlib.import_module(name, __package__))
        except Exception as exc:  # a bug in one part must not stop the rest from loading
            print(f"UniK3D: could not load {name.lstrip('.')}: {exc}", file=sys.stderr)
    return found


def register() -> None:
    for cls in _CLASSES:
        bpy.utils.register_class(cls)
    operators.register_properties()
    camera_ops.register_handlers()  # exact rigs find their ray map in every file opened
    for module in _part_modules():
        try:
            for cls in getattr(module, "CLASSES", ()):
                bpy.utils.register_class(cls)
            if hasattr(module, "register"):
                module.register()
            _registered_parts.append(module)
        except Exception as exc:
            print(f"UniK3D: could not register {module.__name__}: {exc}", file=sys.stderr)
    menus.register()


def unregister() -> None:
    menus.unregister()
    while _registered_parts:
        module = _registered_parts.pop()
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
