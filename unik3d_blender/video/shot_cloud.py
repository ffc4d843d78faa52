"""One cloud for the shot: every N-th frame of a shot's cache fused into one world-space
POINTCLOUD object (4.2: a vertex mesh with Mesh to Points) and a PLY. The maths is `fuse`.

Each frame's points come from the PC2 cache (camera-local) and its colours and confidence from
the `.attrs` file beside it; they are placed in the world with the shot rig's pose at that
frame's timeline frame, as Blender evaluates it (a static rig, or one following a tracked camera:
`along`). Two passes over the chosen frames, one frame in memory at a time: accumulate, then vote.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

import bpy

from .. import points as cloud
from ..cleanup import remove_ids
from ..errors import AddonError
from ..export import write_ply
from ..materials import attribute_material
from . import attrs, build, pc2, shot
from .fuse import VoxelFusion
from .grid import Grid

DEFAULT_VOXEL = 0.02     # metres
DEFAULT_EVERY = 5
DEFAULT_TOLERANCE = 0.03  # relative distance within which two frames agree


def _rig_pose(rig, scene, t: int) -> np.ndarray:
    scene.frame_set(int(t))
    ev = rig.evaluated_get(bpy.context.evaluated_depsgraph_get())
    m = np.array(ev.matrix_world, np.float64)
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)  # rigid: the predictions are metric
    return m


def fuse_shot(meta_path: str | os.PathLike, scene=None, *, every: int = DEFAULT_EVERY,
              voxel: float = DEFAULT_VOXEL, tolerance: float = DEFAULT_TOLERANCE,
              ply_path: str | os.PathLike | None = None, name: str | None = None,
              on_frame=None) -> dict:
    """Fuse the shot whose cache JSON is `meta_path` (its objects must be in this file).

    Returns {"object", "points", "voxels", "frames", "dropped", "ply"}. Bad input raises
    AddonError (one line) before anything is created.
    """
    scene = scene or bpy.context.scene
    if int(every) < 1:
        raise AddonError(f"fuse: every {every}: must be 1 or more")
    if not voxel > 0:
        raise AddonError(f"fuse: voxel size {voxel} must be more than 0 m")
    if ply_path is not None and not os.path.isdir(os.path.dirname(os.path.abspath(ply_path))):
        raise AddonError(f"{ply_path}: folder {os.path.dirname(os.path.abspath(ply_path))} does "
                         "not exist")
    meta_path = Path(meta_path)
    meta = shot.load_meta(meta_path)
    if not meta or not meta.get("grid") or not meta.get("records"):
        raise AddonError(f"{meta_path}: not a UniK3D shot cache (or it has no frames yet)")
    grid = Grid(*meta["grid"])
    pc2_path = meta_path.with_suffix(".pc2")
    head, data = pc2.read(pc2_path)
    found = build.find_objects(str(pc2_path))
    if found is None or found.get("rig") is None:
        raise AddonError(f"{meta_path.name}: the shot's objects are not in this file (its rig "
                         "places the frames in the world); build or open the shot first")
    records = meta["records"][: head["samples"]]
    extra = attrs.read(attrs.path_for(pc2_path), grid.n_vertices)
    chosen = list(range(0, len(records), int(every)))
    rig = found["rig"]
    current = scene.frame_current
    fusion = VoxelFusion(voxel, tolerance)
    try:
        poses = []
        for i in chosen:
            pose = _rig_pose(rig, scene, records[i]["t"])
            poses.append(pose)
            local = np.asarray(data[i], np.float64)
            valid = np.any(local != 0.0, axis=1)  # the grid puts missing points at the centre
            rec = extra[i] if extra is not None and i < len(extra) else None
            fusion.add(local @ pose[:3, :3].T + pose[:3, 3],
                       None if rec is None else rec["rgb"],
                       None if rec is None else rec["confidence"].astype(np.float32), valid)
            if on_frame is not None:
                on_frame("add", i)
        for i, pose in zip(chosen, poses):
            local = np.asarray(data[i], np.float64)
            fusion.vote(pose, local, grid.rows, grid.cols, np.any(local != 0.0, axis=1))
            if on_frame is not None:
                on_frame("vote", i)
    finally:
        scene.frame_set(current)
    fused = fusion.result()
    keep = fused.kept
    if not keep.any():
        raise AddonError(f"{meta_path.name}: no voxel is agreed on by the frames; nothing to fuse")
    name = name or f"{meta.get('name') or meta_path.stem} Fused"
    positions = fused.positions[keep]
    srgb = fused.srgb[keep]
    arrays = {"positions": positions, "radius": np.full(len(positions), 0.5 * voxel, np.float32),
              "confidence": fused.confidence[keep], "full_grid": False,
              "color": cloud.point_colors(srgb, len(positions))}
    created: list = []
    try:
        mat = attribute_material(f"{name} Colour", cloud.COLOR_ATTRIBUTE,
                                 tuple(float(v) for v in arrays["color"][:, :3].mean(0)))
        created.append(mat)
        obj = cloud.build_points_object(None, name, step=1, material=mat, created=created,
                                        arrays=arrays)
        coll = found.get("collection") or scene.collection
        coll.objects.link(obj)
        obj["unik3d_fused_voxel"] = float(voxel)
        obj["unik3d_fused_frames"] = len(chosen)
        if ply_path is not None:
            write_ply(str(ply_path), obj)
    except BaseException:
        remove_ids(created)
        raise
    return {"object": obj, "points": int(keep.sum()), "voxels": fusion.size,
            "frames": len(chosen), "dropped": int((~keep).sum()),
            "ply": str(ply_path) if ply_path is not None else None, "fused": fused, "kept": keep}

