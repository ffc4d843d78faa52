"""Blender work done while the worker's network runs.

Everything that does not depend on the prediction — the packed photo, the mesh's faces, edges
and UVs, the point cloud's points and colours — only needs the decoded image, which the worker
sends before its network starts (an "image" event). Building those datablocks then overlaps the
network, so that after the prediction arrives only positions and per-point values remain.

Nothing prebuilt is linked into a scene: until `build_from_prediction` takes it, it is a set of
orphan datablocks, removed again by `discard` (cancel, failure) and never seen by the user.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

import bpy
import numpy as np

from ..geometry import materials, mesh, points
from .cleanup import remove_ids

PARTS = ("image", "mesh", "cloud")


@dataclass
class Prebuilt:
    height: int
    width: int
    mesh_step: int
    points_step: int
    image: bpy.types.Image | None = None
    mesh: bpy.types.Mesh | None = None
    cloud: bpy.types.Object | None = None
    # Every datablock of each part (the cloud's object, its data and, in 4.2, its node group).
    part_ids: dict = field(default_factory=lambda: {p: [] for p in PARTS})

    @property
    def ids(self) -> list:
        return [i for p in PARTS for i in self.part_ids[p]]

    def alive(self) -> bool:
        """False when any datablock has gone (e.g. an undo while the network ran)."""
        try:
            for idb in self.ids:
                idb.name  # noqa: B018  (raises ReferenceError once removed)
        except ReferenceError:
            return False
        return True

    def matches(self, height: int, width: int, mesh_step: int, points_step: int) -> bool:
        return (self.height, self.width, self.mesh_step, self.points_step) == (height, width, mesh_step, points_step)

    def discard(self, parts: Iterable[str] = PARTS) -> None:
        """Remove the datablocks of these parts (all by default)."""
        for part in parts:
            remove_ids(self.part_ids[part])
            self.part_ids[part] = []
            setattr(self, part, None)


def prebuild(pixels: np.ndarray, name: str, outputs: Iterable[str], *, mesh_step: int | None = None,
             points_step: int | None = None, pack_image: bool = True,
             image_file: str | None = None) -> Prebuilt:
    """The prediction-independent part of a reconstruction of `pixels` (H×W×3 sRGB uint8, the
    image exactly as the worker decoded it), named as `build_from_prediction` would name it.
    `image_file`: the source file, when Blender's own loader shows exactly these pixels (the
    worker says so); it is then packed as it is instead of the pixels."""
    if not (isinstance(pixels, np.ndarray) and pixels.ndim == 3 and pixels.shape[2] == 3
            and pixels.dtype == np.uint8):
        raise ValueError(f"expected H×W×3 uint8 pixels, got {getattr(pixels, 'shape', None)}")
    h, w = pixels.shape[:2]
    outputs = tuple(outputs)
    pre = Prebuilt(h, w, int(mesh_step or mesh.auto_step(h, w)), int(points_step or points.auto_step(h, w)))
    try:
        if pack_image:
            if image_file:
                pre.image = materials.file_image(name, image_file, (w, h))
            if pre.image is None:
                pre.image = materials.new_image(name, pixels)
            pre.part_ids["image"].append(pre.image)
        if "mesh" in outputs and h > 1 and w > 1:
            pre.mesh = mesh.topology_mesh(f"{name} Mesh", h, w, pre.mesh_step)
            pre.part_ids["mesh"].append(pre.mesh)
        if "points" in outputs:
            pre.cloud = points.prebuilt_cloud(f"{name} Points", pixels, pre.points_step, pre.part_ids["cloud"])
    except BaseException:
        pre.discard()
        raise
    return pre
