"""One cloud for the shot: every N-th frame of a shot's cache fused into one world-space
POINTCLOUD object (4.2: a vertex mesh with Mesh to Points), a PLY, and optionally a mesh of the
fused surface for a static set. The maths is `fuse` and `fuse_mesh`.

Each frame's points come from the PC2 cache (camera-local) and its colours and confidence from
the `.attrs` file beside it; they are placed in the world with the shot rig's pose at that
frame's timeline frame, as Blender evaluates it (a static rig, or one following a tracked camera:
`along`). Two passes over the chosen frames, one frame in memory at a time: accumulate, then vote.
"""
from __future__ import annotations

import os
from pathlib import Path

import bpy
import numpy as np

from .. import validate
from ..errors import AddonError
from ..geometry import points as cloud
from ..geometry.export import write_ply
from ..geometry.materials import attribute_material
from ..geometry.mesh import set_attribute
from ..pipeline.cleanup import remove_ids
from . import attrs, build, pc2, shot
from .fuse import VoxelFusion
from .fuse_mesh import SurfaceFusion
from .grid import Grid

DEFAULT_VOXEL = 0.02     # metres
DEFAULT_EVERY = 5
DEFAULT_TOLERANCE = 0.03  # relative distance within which two frames agree
# The mesh's voxel, when not given: this many times the spacing of a frame's grid rays at the
# median distance (finer leaves holes between the rays of one frame), and never finer than the
# cloud's voxel.
MESH_FOOTPRINTS = 1.5


def check_options(every: int, voxel: float, mesh_voxel: float | None = None,
                  ply_path: str | os.PathLike | None = None) -> None:
    """One line (AddonError) for a fuse setting that cannot work; the CLI asks before its run."""
    if int(every) < 1:
        raise AddonError(f"fuse: every {every}: must be 1 or more")
    validate.check_voxel(voxel, "fuse: voxel size")
    validate.check_voxel(mesh_voxel, "fuse: mesh voxel size")
    if ply_path is not None and not os.path.isdir(os.path.dirname(os.path.abspath(ply_path))):
        raise AddonError(f"{ply_path}: folder {os.path.dirname(os.path.abspath(ply_path))} does "
                         "not exist")


def _rig_pose(rig, scene, t: int) -> np.ndarray:
    scene.frame_set(int(t))
    ev = rig.evaluated_get(bpy.context.evaluated_depsgraph_get())
    m = np.array(ev.matrix_world, np.float64)
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)  # rigid: the predictions are metric
    return m


def fuse_shot(meta_path: str | os.PathLike, scene=None, *, every: int = DEFAULT_EVERY,
              voxel: float = DEFAULT_VOXEL, tolerance: float = DEFAULT_TOLERANCE,
              ply_path: str | os.PathLike | None = None, name: str | None = None,
              mesh: bool = False, mesh_voxel: float | None = None, on_frame=None) -> dict:
    """Fuse the shot whose cache JSON is `meta_path` (its objects must be in this file).

    `mesh`: also a mesh of the fused surface (`mesh_voxel` metres, default from the grid's ray
    spacing), for a static set; places the frames see through (moving things) are carved away.

    Returns {"object", "points", "voxels", "frames", "dropped", "ply", "mesh", "mesh_voxel"}. Bad
    input raises AddonError (one line) before anything is created.
    """
    scene = scene or bpy.context.scene
    check_options(every, voxel, mesh_voxel, ply_path)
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
    surface = None
    if mesh:
        size = mesh_voxel or max(voxel, MESH_FOOTPRINTS * ray_spacing(np.asarray(data[chosen[0]]), grid))
        surface = SurfaceFusion(size)
    try:
        poses = []
        for i in chosen:
            pose = _rig_pose(rig, scene, records[i]["t"])
            poses.append(pose)
            local = np.asarray(data[i], np.float64)
            valid = np.any(local != 0.0, axis=1)  # the grid puts missing points at the centre
            rec = extra[i] if extra is not None and i < len(extra) else None
            rgb = None if rec is None else rec["rgb"]
            conf = None if rec is None else rec["confidence"].astype(np.float32)
            fusion.add(local @ pose[:3, :3].T + pose[:3, 3], rgb, conf, valid)
            if surface is not None:
                dist = np.linalg.norm(local, axis=1)
                dirs = (local / np.where(valid, dist, 1.0)[:, None]) @ pose[:3, :3].T
                surface.add(pose[:3, 3], dirs, np.where(valid, dist, np.nan), rgb, conf)
            if on_frame is not None:
                on_frame("add", i)
        for i, pose in zip(chosen, poses):
            local = np.asarray(data[i], np.float64)
            valid = np.any(local != 0.0, axis=1)
            fusion.vote(pose, local, grid.rows, grid.cols, valid)
            if surface is not None:
                rec = extra[i] if extra is not None and i < len(extra) else None
                surface.carve(pose, local, grid.rows, grid.cols, valid,
                              None if rec is None else rec["confidence"].astype(np.float32))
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
    surface_mesh = None
    if surface is not None:
        surface_mesh = surface.mesh()
        if not len(surface_mesh[1]):
            raise AddonError(f"{meta_path.name}: the frames agree on no closed surface at "
                             f"{surface.voxel:.3g} m voxels; try a larger mesh voxel or more frames")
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
        mesh_obj = None
        if surface_mesh is not None:
            mesh_obj = _surface_object(f"{name} Mesh", *surface_mesh, mat, created)
            coll.objects.link(mesh_obj)
            mesh_obj["unik3d_fused_voxel"] = float(surface.voxel)
            mesh_obj["unik3d_fused_frames"] = len(chosen)
        if ply_path is not None:
            write_ply(str(ply_path), obj)
    except BaseException:
        remove_ids(created)
        raise
    return {"object": obj, "points": int(keep.sum()), "voxels": fusion.size,
            "frames": len(chosen), "dropped": int((~keep).sum()),
            "ply": str(ply_path) if ply_path is not None else None, "fused": fused, "kept": keep,
            "mesh": mesh_obj, "mesh_voxel": None if surface is None else surface.voxel}


def ray_spacing(local: np.ndarray, grid: Grid) -> float:
    """Median distance (m) between neighbouring grid points of one frame along its rows: how far
    apart one frame's rays land on the set."""
    p = np.asarray(local, np.float64).reshape(len(grid.rows), len(grid.cols), 3)
    ok = np.any(p != 0.0, axis=2)
    gap = np.linalg.norm(p[:, 1:] - p[:, :-1], axis=2)
    near = ok[:, 1:] & ok[:, :-1]
    # Across depth edges the gap is the jump, not the spacing: the median ignores those.
    return float(np.median(gap[near])) if near.any() else 0.0


def _surface_object(name: str, verts: np.ndarray, quads: np.ndarray, srgb: np.ndarray, material,
                    created: list):
    data = bpy.data.meshes.new(name)
    created.append(data)
    data.vertices.add(len(verts))
    data.vertices.foreach_set("co", np.ascontiguousarray(verts, np.float32).ravel())
    data.loops.add(4 * len(quads))
    data.loops.foreach_set("vertex_index", np.ascontiguousarray(quads, np.int32).ravel())
    data.polygons.add(len(quads))
    data.polygons.foreach_set("loop_start", np.arange(0, 4 * len(quads), 4, dtype=np.int32))
    data.update(calc_edges=True)
    set_attribute(data, cloud.COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT",
                  cloud.point_colors(srgb, len(verts)), "color")
    data.materials.append(material)
    obj = bpy.data.objects.new(name, data)
    created.append(obj)
    return obj

