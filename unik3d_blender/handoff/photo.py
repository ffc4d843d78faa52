"""A photo's compositing passes as an EXR, from Blender: the rig placed in the scene gives the
world (align, Set Floor, Set Scale) and the camera gives the header's matrices.

* `write_prediction_passes`: from the full-resolution prediction (the build, the command line's
  `--passes`, `reconstruct_image(passes=...)`).
* `write_scene_passes`: from the reconstruction as it stands in the scene, for the Layout
  panel's Write Passes: the mesh's vertices (camera-local, Set Scale applied) at their pixels
  (its UVs), linear on the triangles the mesh still has, nearest vertex across its cut faces.
  At mesh step 1 every pixel is a vertex and this equals the prediction's passes.
"""
from __future__ import annotations

import json
import os

import bpy
import numpy as np

from .. import validate
from ..camera.rays import camera_rays
from ..errors import AddonError
from ..files import write_replacing
from ..geometry.materials import image_pixels_u8
from ..geometry.sampling import CV_TO_LOCAL, sample_indices
from ..lens.camera_fit import CameraFit
from ..lens.rays import camera_props
from ..prediction import Prediction
from . import passes
from .lens import export_pinhole, is_panorama


def check_target(path: str | os.PathLike) -> str:
    """An absolute .exr path whose folder exists and may be written."""
    return validate.check_output_file(path, "passes file", (".exr",))


def camera_lens(camera_obj, width: int, height: int) -> tuple[dict, np.ndarray | None]:
    """(the lens's Blender properties, its rays when the properties do not give them): the
    exact rig stands for its stored parametric fit, with the ray map as its rays."""
    data = camera_obj.data
    if data.type == "CUSTOM":
        stored = data.get("unik3d_parametric")
        props = CameraFit.from_dict(json.loads(stored)).params if stored else {"type": "CUSTOM"}
        return props, camera_rays(data, width, height)
    return camera_props(data), None


def lens_notes(props: dict) -> dict[str, str]:
    if is_panorama(props):
        return {"lens": f"panorama ({props.get('panorama_type', 'PANO').lower()}): no pinhole shows it, "
                        "so no worldToNDC"}
    if props.get("type") != "PERSP":
        return {"lens": f"{str(props.get('panorama_type', props.get('type'))).lower()}: worldToNDC is the "
                        "pinhole its ST-maps undistort to"}
    return {}


def frame_for(rig_obj, camera_obj, width: int, height: int, up_axis: str,
              rays: np.ndarray | None = None, fit: CameraFit | None = None,
              scale: float = 1.0) -> tuple[passes.Frame, dict[str, str]]:
    """Where a photo's passes sit: the camera's world matrix (the rig's when there is no camera
    object) in the file's world, and the lens as a pinhole."""
    up = passes.up_matrix(up_axis)
    if camera_obj is not None:
        props, lens_rays = camera_lens(camera_obj, width, height)
        world = np.array(camera_obj.matrix_world, np.float64)
    else:
        fit = fit if fit is not None else _fit(rays)
        props, lens_rays = dict(fit.params), None
        world = np.array(rig_obj.matrix_world, np.float64)
    pinhole = export_pinhole(props, width, height, lens_rays)
    return passes.Frame(up @ world, width, height, pinhole, scale), lens_notes(props)


def _fit(rays: np.ndarray | None) -> CameraFit:
    from ..camera.rays import fit_camera
    if rays is None:
        raise AddonError("passes without a camera need the prediction's rays")
    return fit_camera(rays)


def _rig_camera(rig_obj):
    from ..camera import rig
    return next((o for o in rig_obj.children if rig.is_rig_camera(o)), None)


def write_prediction_passes(path: str | os.PathLike, pred: Prediction, rig_obj, *, up_axis: str = "Z",
                            half: bool = False, fit: CameraFit | None = None) -> str:
    """The passes of `pred` as placed by `rig_obj` (its camera child gives the lens, else `fit`
    or a fit of the predicted rays); returns the path."""
    path = check_target(path)
    scale = float(rig_obj.get("unik3d_scale", 1.0))
    frame, notes = frame_for(rig_obj, _rig_camera(rig_obj), pred.width, pred.height, up_axis,
                             pred.rays, fit, scale)
    rows = passes.array_rows(pred.points, pred.confidence, pred.image)
    return write_replacing(path, lambda tmp: passes.write(tmp, rows, frame, up_axis, half, notes),
                           "the passes", ".exr")


def _mesh_of(rig_obj):
    return next((o for o in rig_obj.children if o.type == "MESH" and "unik3d_mesh_step" in o), None)


def _vertex_pixels(mesh, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Each vertex's pixel (row, col) from its UVs (pixel centres, v up); −1 for a vertex no
    face uses."""
    nv, nc = len(mesh.vertices), len(mesh.loops)
    rows = np.full(nv, -1, np.int64)
    cols = np.full(nv, -1, np.int64)
    uv_layer = mesh.uv_layers.active
    if uv_layer is None or nc == 0:
        return rows, cols
    corner_vert = np.empty(nc, np.int32)
    mesh.loops.foreach_get("vertex_index", corner_vert)
    uv = np.empty(2 * nc, np.float32)
    uv_layer.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    cols[corner_vert] = np.rint(uv[:, 0].astype(np.float64) * width - 0.5).astype(np.int64)
    rows[corner_vert] = np.rint((1.0 - uv[:, 1].astype(np.float64)) * height - 0.5).astype(np.int64)
    return rows, cols


def _triangle_pixels(mesh, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The evaluated mesh's triangles as corner indices plus every corner's pixel."""
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    tris = np.empty(3 * nt, np.int32)
    mesh.loop_triangles.foreach_get("loops", tris)
    nc = len(mesh.loops)
    uv = np.empty(2 * nc, np.float32)
    if mesh.uv_layers.active is not None and nc:
        mesh.uv_layers.active.data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    cols = np.rint(uv[:, 0].astype(np.float64) * width - 0.5).astype(np.int64)
    rows = np.rint((1.0 - uv[:, 1].astype(np.float64)) * height - 0.5).astype(np.int64)
    return tris.reshape(-1, 3), rows, cols


def scene_rows(rig_obj) -> tuple[passes.Rows, int, int]:
    """The passes' `Rows` of a reconstruction from its mesh (see the module's docstring), and
    the picture's size."""
    size = rig_obj.get("unik3d_size")
    mesh_obj = _mesh_of(rig_obj)
    if size is None or mesh_obj is None:
        raise AddonError(f"{rig_obj.name}: Write Passes needs the reconstruction's mesh (reconstruct "
                         "with the mesh output, or write passes from the command line with --passes)")
    w, h = int(size[0]), int(size[1])
    step = int(mesh_obj["unik3d_mesh_step"])
    mesh = mesh_obj.data
    nv = len(mesh.vertices)
    if nv == 0:
        raise AddonError(f"{mesh_obj.name}: the mesh has no vertices")
    co = np.empty(3 * nv, np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    conf = None
    if "confidence" in mesh.attributes and mesh.attributes["confidence"].domain == "POINT":
        conf = np.empty(nv, np.float32)
        mesh.attributes["confidence"].data.foreach_get("value", conf)
    rows_idx, cols_idx = sample_indices(h, step), sample_indices(w, step)
    vr, vc = _vertex_pixels(mesh, w, h)
    gi, gj = np.searchsorted(rows_idx, vr), np.searchsorted(cols_idx, vc)
    gi_c, gj_c = np.minimum(gi, len(rows_idx) - 1), np.minimum(gj, len(cols_idx) - 1)
    on_grid = (vr >= 0) & (rows_idx[gi_c] == vr) & (cols_idx[gj_c] == vc)
    grid = np.full((len(rows_idx), len(cols_idx), 3), np.nan)
    grid[gi_c[on_grid], gj_c[on_grid]] = co[on_grid] * CV_TO_LOCAL        # back to OpenCV
    grid_conf = None
    if conf is not None:
        grid_conf = np.full((len(rows_idx), len(cols_idx)), np.nan)
        grid_conf[gi_c[on_grid], gj_c[on_grid]] = conf[on_grid]
    # Which triangles the mesh shows: the evaluated one (its Cleanup cuts depth jumps).
    depsgraph = bpy.context.evaluated_depsgraph_get()
    evaluated = mesh_obj.evaluated_get(depsgraph)
    shown = evaluated.to_mesh()
    try:
        tris, cr, cc = _triangle_pixels(shown, w, h)
    finally:
        evaluated.to_mesh_clear()
    faces = passes.grid_faces(cr, cc, tris, rows_idx, cols_idx)
    image = _photo_pixels(rig_obj, w, h)
    return passes.grid_rows(rows_idx, cols_idx, grid, grid_conf, faces, w, image), w, h


def _photo_pixels(rig_obj, width: int, height: int) -> np.ndarray | None:
    camera = _rig_camera(rig_obj)
    images = [b.image for b in camera.data.background_images if b.image is not None] if camera else []
    for img in images:
        if tuple(img.size) == (width, height):
            try:
                return image_pixels_u8(img)
            except AddonError:
                return None
    return None


def write_scene_passes(path: str | os.PathLike, rig_obj, *, up_axis: str = "Z", half: bool = False) -> str:
    """The passes of the reconstruction under `rig_obj` as it is in the scene (Write Passes)."""
    path = check_target(path)
    rows, w, h = scene_rows(rig_obj)
    camera = _rig_camera(rig_obj)
    if camera is None:
        raise AddonError(f"{rig_obj.name}: Write Passes needs the reconstruction's camera")
    # The mesh's vertices already carry Set Scale: no scale here.
    frame, notes = frame_for(rig_obj, camera, w, h, up_axis)
    notes["source"] = f"mesh vertices every {int(_mesh_of(rig_obj)['unik3d_mesh_step'])} pixels"
    return write_replacing(path, lambda tmp: passes.write(tmp, rows, frame, up_axis, half, notes),
                           "the passes", ".exr")
