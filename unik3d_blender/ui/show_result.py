"""After a reconstruction: select what was made, make it active, and frame it in every 3D View,
so the artist sees the result without hunting for it."""
from __future__ import annotations

import bpy

# Which new object becomes active, first found first: the camera, so that the sidebar's Camera
# Rig panel shows it and Ctrl+Numpad 0 looks through it straight away.
ACTIVE_ORDER = ("camera", "mesh", "points", "rig", "rays")
OBJECT_KEYS = ("rig", "camera", "mesh", "points", "rays")


def new_objects(created: dict) -> list:
    return [created[k] for k in OBJECT_KEYS if isinstance(created.get(k), bpy.types.Object)]


def select_result(created: dict | list[dict], view_layer=None) -> bpy.types.Object | None:
    """Select exactly the new objects of one reconstruction or several (everything else
    deselected) and make one of the last one's active; returns the active one, or None when
    none of them is in the view layer."""
    view_layer = view_layer or bpy.context.view_layer
    view_layer.update()        # a collection linked just now is in the view layer after this
    results = [created] if isinstance(created, dict) else list(created)
    objects = [o for made in results for o in new_objects(made) if view_layer.objects.get(o.name) == o]
    if not objects:
        return None
    for obj in view_layer.objects:
        if obj.select_get(view_layer=view_layer):
            obj.select_set(False, view_layer=view_layer)
    for obj in objects:
        obj.select_set(True, view_layer=view_layer)
    last = next(made for made in reversed(results) if any(o in objects for o in new_objects(made)))
    active = next(last[k] for k in ACTIVE_ORDER if last.get(k) in objects)
    view_layer.objects.active = active
    return active


def frame_selected(context) -> int:
    """View Selected in every 3D View of every window (none in the bpy module); returns how many
    views were framed. A view looking through a camera locked to it is left alone: framing it
    would move the user's camera."""
    wm = getattr(context, "window_manager", None)
    framed = 0
    for window in (wm.windows if wm is not None else ()):
        for area in window.screen.areas:
            if area.type != 'VIEW_3D':
                continue
            space = area.spaces.active
            region = next((r for r in area.regions if r.type == 'WINDOW'), None)
            r3d = getattr(space, "region_3d", None)
            if region is None or r3d is None:
                continue
            if r3d.view_perspective == 'CAMERA' and space.lock_camera:
                continue
            try:
                with context.temp_override(window=window, area=area, region=region):
                    bpy.ops.view3d.view_selected()
                framed += 1
            except RuntimeError:  # a view that cannot frame now (e.g. mid-redraw): skip it
                continue
    return framed


def camera_hint(created: dict, scene) -> str:
    """How to look through the reconstructed camera, as the report says it."""
    cam = created.get("camera")
    if cam is None:
        return ""
    if scene is not None and scene.camera == cam:
        return "look through its camera with Numpad 0 (View > Cameras > Active Camera)"
    return ("look through its camera with Ctrl+Numpad 0 while it is active "
            "(View > Cameras > Set Active Object as Camera)")


def show_result(created: dict | list[dict], context) -> str:
    """Select, activate and frame the new objects (of one reconstruction or several); returns the
    camera hint for the report (the last one's)."""
    view_layer = getattr(context, "view_layer", None)
    if view_layer is not None and select_result(created, view_layer) is not None:
        frame_selected(context)
    last = created if isinstance(created, dict) else (list(created) or [{}])[-1]
    return camera_hint(last, getattr(context, "scene", None))
