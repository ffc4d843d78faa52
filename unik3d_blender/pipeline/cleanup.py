"""Undo a half-made reconstruction: remove the datablocks it created, newest first."""
from __future__ import annotations

import bpy

# bpy.data collections by ID type.
_DATA_BY_TYPE = {
    "OBJECT": "objects", "MESH": "meshes", "POINTCLOUD": "pointclouds", "CAMERA": "cameras",
    "MATERIAL": "materials", "IMAGE": "images", "NODETREE": "node_groups", "COLLECTION": "collections",
}


def remove_ids(ids: list) -> None:
    """Delete these datablocks (newest first); tolerant of ones already removed (an undo)."""
    for idb in reversed(ids):
        try:
            coll = getattr(bpy.data, _DATA_BY_TYPE.get(idb.id_type, ""), None)
            if coll is not None and idb.name in coll and coll[idb.name] == idb:
                coll.remove(idb)
        except ReferenceError:
            pass


# Everything a build can add, by bpy.data collection (the exact rig's shader is a text).
_BUILT_KINDS = (*_DATA_BY_TYPE.values(), "texts")
# What a build sets on the scene's render settings (camera/rig.py: set_render_size).
RENDER_SETTINGS = ("resolution_x", "resolution_y", "resolution_percentage", "pixel_aspect_x", "pixel_aspect_y")


class Rollback:
    """Takes a file back to how it was when this was made: every datablock of the kinds a build
    adds that is new since then is removed, and the scene settings a build sets (render size,
    the scene camera) are put back. For runs of several builds, where one failing must leave
    nothing of the others either."""

    def __init__(self, scene: bpy.types.Scene) -> None:
        self.scene = scene
        self.before = {kind: {idb.as_pointer() for idb in getattr(bpy.data, kind)} for kind in _BUILT_KINDS}
        self.render = {key: getattr(scene.render, key) for key in RENDER_SETTINGS}
        self.camera = scene.camera

    def undo(self) -> None:
        new = [idb for kind in _BUILT_KINDS for idb in getattr(bpy.data, kind)
               if idb.as_pointer() not in self.before[kind]]
        if new:
            bpy.data.batch_remove(new)
        try:
            for key, value in self.render.items():
                setattr(self.scene.render, key, value)
            if self.scene.camera != self.camera:
                self.scene.camera = self.camera
        except ReferenceError:   # the scene itself is gone
            pass
