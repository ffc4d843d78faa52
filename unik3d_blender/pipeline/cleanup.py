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
