"""Blender API drift between 4.2 LTS and 5.0, in one place."""
from __future__ import annotations

import bpy

VERSION: tuple[int, int, int] = tuple(bpy.app.version)  # type: ignore[assignment]

# Converting a vertex-only mesh straight to POINTCLOUD exists from 5.0 on; before, use Geometry
# Nodes "Mesh to Points".
HAS_POINTCLOUD_CONVERT = VERSION >= (5, 0, 0)
# The OSL "CUSTOM" camera type arrived in 4.5.
HAS_CUSTOM_CAMERA = VERSION >= (4, 5, 0)
# The CENTRAL_CYLINDRICAL panorama arrived in 4.3 (4.2 LTS has the other five).
PANORAMA_TYPES = tuple(bpy.types.Camera.bl_rna.properties["panorama_type"].enum_items.keys())
EEVEE_ENGINE = "BLENDER_EEVEE" if VERSION >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"
# New materials and worlds start without nodes before 5.0 (use_nodes is deprecated in 5.0).
NEEDS_USE_NODES = VERSION < (5, 0, 0)
# Whether Blender's USD exporter writes point clouds (UsdGeomPoints): 4.2 LTS writes none.
USD_EXPORTS_POINTS = "export_points" in bpy.ops.wm.usd_export.get_rna_type().properties


def enable_nodes(idblock) -> None:
    """Make sure a new material or world has a node tree, on every supported version."""
    if NEEDS_USE_NODES or not getattr(idblock, "node_tree", None):
        idblock.use_nodes = True


def active_strip(scene):
    editor = scene.sequence_editor
    if editor is None:
        return None
    return getattr(editor, "active_strip", None)
