"""`stabilise = scale` for a shot: once every frame is in the cache, each frame's positions are
scaled in place by its factor (`stabilise`; the ratios are measured on the raw frames first), and
the factors are stored on the shot (the cache JSON's "stabilise" entry and the collection's
`unik3d_scale_factors`).

It runs on the finished cache, not while frames stream in, so a cancelled run leaves raw frames
that a resumed run completes and then stabilises as a whole, and a finished shot is never scaled
twice (the JSON records that it was). With the shot along a tracked camera, the camera's motion is
read from the rig as Blender evaluates it at each frame.
"""
from __future__ import annotations

import bpy
import numpy as np

from . import attrs, pc2, project, stabilise
from .grid import Grid


def _poses(rig, scene, timeline: list[int]) -> list[np.ndarray]:
    current = scene.frame_current
    out = []
    try:
        for t in timeline:
            scene.frame_set(int(t))
            m = np.array(rig.evaluated_get(bpy.context.evaluated_depsgraph_get()).matrix_world,
                         np.float64)
            m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)
            out.append(m)
    finally:
        scene.frame_set(current)
    return out


def stabilise_cache(pc2_path, grid: Grid, records: list[dict], rig=None, scene=None,
                    lens: bool = False) -> list[float]:
    """Scale every sample of the PC2 at `pc2_path` in place; returns the per-frame factors.
    With `lens`, each frame's rays are also moved to the smoothed pinhole and its record's
    "lens" updated to match (the records are changed in place)."""
    head = pc2.read_header(pc2_path)
    shape = (head["samples"], head["points"], 3)
    data = np.memmap(pc2_path, dtype="<f4", mode="r+", offset=pc2.HEADER_SIZE, shape=shape)
    extra = attrs.read(attrs.path_for(pc2_path), grid.n_vertices)

    def conf(i):
        if extra is None or i >= len(extra):
            return None
        return extra[i]["confidence"].astype(np.float32)

    poses = None
    if rig is not None and rig.get("unik3d_along_camera"):
        poses = _poses(rig, scene or bpy.context.scene, [r["t"] for r in records[: shape[0]]])
    ratios = [None]
    for k in range(1, shape[0]):  # two frames in memory at a time
        ratios.append(stabilise.pair_ratio(data[k - 1], data[k], grid.rows, grid.cols,
                                           conf(k - 1), conf(k),
                                           None if poses is None else poses[k - 1],
                                           None if poses is None else poses[k]))
    factors = stabilise.factors(ratios)
    for k, factor in enumerate(factors):
        data[k] *= np.float32(factor)
    if lens:
        fits = [project.projection(np.asarray(data[k]), grid.rows, grid.cols)
                for k in range(shape[0])]
        smooth = stabilise.smooth_intrinsics(fits)
        for k in range(shape[0]):
            if fits[k] is None or records[k].get("lens") is None:
                continue
            data[k] = stabilise.reproject(data[k], grid.rows, grid.cols, smooth[k])
            records[k]["lens"] = stabilise.adjusted_lens(records[k]["lens"], fits[k], smooth[k],
                                                         grid.width, grid.height)
    data.flush()
    del data
    return [float(f) for f in factors]
