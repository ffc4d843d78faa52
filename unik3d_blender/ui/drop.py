"""Photos dragged onto the 3D View: a file handler (Blender 4.1+) that hands them to Reconstruct
Image, which opens its dialog with the options of the last run.

Blender offers every handler that accepts a drop in a menu, so ours stands beside its own
"Add empty image" and "Add camera background image". Only image files the worker reads, and
only over the 3D View: movies stay the Sequencer's (Reconstruct Strip is in the strip's menu).
"""
from __future__ import annotations

import bpy

from .job import IMAGE_EXTENSIONS


def accepts_drop(context) -> bool:
    """Whether a drop here is ours: over a 3D View, nowhere else."""
    area = getattr(context, "area", None)
    return area is not None and area.type == 'VIEW_3D'


class UNIK3D_FH_reconstruct_image(bpy.types.FileHandler):
    bl_idname = "UNIK3D_FH_reconstruct_image"
    bl_label = "Reconstruct in 3D (UniK3D)"
    bl_import_operator = "unik3d.reconstruct_image"
    bl_file_extensions = ";".join(IMAGE_EXTENSIONS)

    @classmethod
    def poll_drop(cls, context) -> bool:
        return accepts_drop(context)


CLASSES = (UNIK3D_FH_reconstruct_image,)
