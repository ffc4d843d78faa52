"""Point cloud: one point per sampled pixel with a finite prediction.

Attributes: `Color` (linear float RGBA from the source image; capitalised because Cycles does not
read a point-cloud attribute named lowercase `color`, checked with bpy 5.0.1), `confidence`, and
`radius` = half the pixel's footprint diagonal, ρ · θ · step / √2 (θ = angle between neighbouring
pixels' rays), i.e. the disc that just covers the pixel, so the cloud renders without holes.

Blender 5.0 converts a vertex-only mesh to a POINTCLOUD object; 4.2 cannot, so there the object
stays a mesh with a Geometry Nodes "Mesh to Points" modifier (radius and material set in it).
"""
from __future__ import annotations

import math

import bpy
import numpy as np

from .. import compat
from ..prediction import PixelSource
from .materials import srgb_to_linear
from .mesh import auto_step as mesh_auto_step
from .mesh import finite_mask, set_attribute, subsample
from .sampling import CV_TO_LOCAL, sample_indices

# Default density: the finest step under this many points (a 1 MP photo keeps every pixel, a
# 12 MP one every 4th: ~0.75 M points, ~12 MB of the .blend).
MAX_AUTO_POINTS = 1_100_000
COLOR_ATTRIBUTE = "Color"


def auto_step(height: int, width: int, max_points: int = MAX_AUTO_POINTS) -> int:
    """Smallest pixel step that keeps the cloud under `max_points` (1 up to ~2 MP)."""
    return mesh_auto_step(height, width, max_points)


def neighbour_pixels(height: int, width: int, rows: np.ndarray, cols: np.ndarray) -> tuple:
    """The grids of each sampled pixel's right, left, lower and upper neighbour, as (the part of
    the rows × cols grid that has that neighbour, the neighbours' rows, their cols)."""
    rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
    right, left = _run(cols + 1 < width), _run(cols >= 1)
    down, up = _run(rows + 1 < height), _run(rows >= 1)
    return ((np.s_[:, right], rows, cols[right] + 1), (np.s_[:, left], rows, cols[left] - 1),
            (np.s_[down, :], rows[down] + 1, cols), (np.s_[up, :], rows[up] - 1, cols))


def _run(mask: np.ndarray) -> slice | np.ndarray:
    """`mask` as a slice when its True entries are one run (increasing pixel indices: all but
    the first or the last), so that the grid parts it picks are views, not copies."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return slice(0, 0)
    if idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return mask


def pixel_angle_at(rays: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """`pixel_angle(rays)[rows][:, cols]`, the same numbers, computed at the sampled pixels only
    (a 12 MP photo's cloud samples every 4th pixel: no full-size intermediates)."""
    h, w = rays.shape[:2]
    return pixel_angle_from(lambda r, c: rays[r][:, c], h, w, rows, cols)


def pixel_angle_from(rays_at, height: int, width: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """`pixel_angle_at` from `rays_at(rows, cols)`, the rays of a grid of pixels: only the
    sampled pixels and their `neighbour_pixels` are read."""
    centre = rays_at(np.asarray(rows, np.int64), np.asarray(cols, np.int64))
    total = np.zeros(centre.shape[:2], np.float32)
    count = np.zeros(centre.shape[:2], np.float32)
    # Same order of the sums as pixel_angle: right, left, down, up neighbour.
    with np.errstate(invalid="ignore"):
        for where, n_rows, n_cols in neighbour_pixels(height, width, rows, cols):
            if centre[where].size == 0:
                continue
            d = centre[where] - rays_at(n_rows, n_cols)
            chord = np.sqrt(np.einsum("...i,...i->...", d, d))
            ok = np.isfinite(chord)
            if ok.all():    # the usual case: no masking passes
                total[where] += chord
                count[where] += np.float32(1)
            else:
                total[where] += np.where(ok, chord, np.float32(0))
                count[where] += ok
        mean_chord = total / np.maximum(count, np.float32(1))
        angle = 2.0 * np.arcsin(np.minimum(mean_chord * np.float32(0.5), np.float32(1)))
    return np.where(count > 0, angle, np.float32(1e-3)).astype(np.float32, copy=False)


def pixel_angle(rays: np.ndarray) -> np.ndarray:
    """(H,W) angle in radians between each pixel's ray and its neighbours' (mean over the up to
    four neighbours that have a finite ray; 1e-3 for a lone pixel)."""
    h, w = rays.shape[:2]
    total = np.zeros((h, w), np.float32)
    count = np.zeros((h, w), np.float32)
    with np.errstate(invalid="ignore"):
        for a, b, lo, hi in ((rays[:, :-1], rays[:, 1:], np.s_[:, :-1], np.s_[:, 1:]),
                             (rays[:-1], rays[1:], np.s_[:-1], np.s_[1:])):
            if a.size == 0:
                continue
            d = a - b
            chord = np.sqrt(np.einsum("...i,...i->...", d, d))
            ok = np.isfinite(chord)
            if not ok.all():
                chord = np.where(ok, chord, np.float32(0))
            total[lo] += chord
            total[hi] += chord
            count[lo] += ok
            count[hi] += ok
        mean_chord = total / np.maximum(count, np.float32(1))
        angle = 2.0 * np.arcsin(np.minimum(mean_chord * np.float32(0.5), np.float32(1)))  # chord → angle
    return np.where(count > 0, angle, np.float32(1e-3)).astype(np.float32, copy=False)


def cloud_pixels(height: int, width: int, step: int) -> list[tuple[np.ndarray, np.ndarray, tuple[str, ...]]]:
    """What `cloud_arrays` reads: (rows, cols, keys) per grid of pixels: the points' own grid
    and, for the radius, the rays of their neighbours (within the grid itself at step 1)."""
    rows, cols = sample_indices(height, step), sample_indices(width, step)
    grids = [(rows, cols, ("points", "rays", "distance", "confidence"))]
    if step > 1:
        for _, n_rows, n_cols in neighbour_pixels(height, width, rows, cols):
            if len(n_rows) and len(n_cols):
                grids.append((n_rows, n_cols, ("rays",)))
    return grids


def cloud_arrays(pred: PixelSource, step: int = 1, colors: bool = True) -> dict[str, np.ndarray]:
    """Positions (camera-local), colour, radius, confidence and pixel of every point.
    `full_grid`: every grid pixel made a point (the usual case). `colors=False` leaves the
    colours out of a full grid (a `prebuilt_cloud` already has them)."""
    h, w = pred.height, pred.width
    rows, cols = sample_indices(h, step), sample_indices(w, step)
    P = pred.values("points", rows, cols)
    D = pred.values("distance", rows, cols)

    def rays_at(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        return pred.values("rays", r, c)

    angle = pixel_angle(rays_at(rows, cols)) if step == 1 else pixel_angle_from(rays_at, h, w, rows, cols)
    radius_grid = D * angle * np.float32(step / math.sqrt(2.0))
    valid = finite_mask(P, None, D) & np.isfinite(radius_grid)
    gh, gw = len(rows), len(cols)
    if valid.all():
        # The usual case: no boolean gathers, just flat views of the grids.
        n = gh * gw
        pick = lambda x: x.reshape(n, *x.shape[2:])  # noqa: E731
        r = np.repeat(rows.astype(np.int32), gw)
        c = np.tile(cols.astype(np.int32), gh)
        # Not read when the colours are left out (a prebuilt cloud has them).
        image = None if pred.image is None or not colors else pick(subsample(pred.image, rows, cols, step))
    else:
        n = int(valid.sum())
        pick = lambda x: x[valid]  # noqa: E731
        r = np.broadcast_to(rows[:, None], (gh, gw))[valid].astype(np.int32)
        c = np.broadcast_to(cols[None, :], (gh, gw))[valid].astype(np.int32)
        image = None if pred.image is None else pred.image[r, c]
    full = bool(valid.all())
    color = None
    if colors or not full:
        color = point_colors(image, n)
    return {
        "full_grid": full,
        "positions": np.ascontiguousarray(pick(P) * CV_TO_LOCAL, np.float32),
        "color": color,
        "radius": np.ascontiguousarray(pick(radius_grid), np.float32),
        "confidence": np.ascontiguousarray(pick(pred.values("confidence", rows, cols)), np.float32),
        "rows": r, "cols": c,
    }


def point_colors(image: np.ndarray | None, n: int) -> np.ndarray:
    """(n, 4) linear RGBA point colours from (n, 3) sRGB uint8 pixels (grey without an image)."""
    color = np.empty((n, 4), np.float32)
    color[:, 3] = 1.0
    color[:, :3] = 0.6 if image is None else srgb_to_linear(image)
    return color


def _points_node_group(name: str) -> bpy.types.NodeTree:
    """4.2 path: Mesh to Points with the stored radius, then the material (`_set_material`)."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    radius = nodes.new("GeometryNodeInputNamedAttribute")
    radius.data_type = "FLOAT"
    radius.inputs["Name"].default_value = "radius"
    to_points = nodes.new("GeometryNodeMeshToPoints")
    to_points.mode = "VERTICES"
    set_mat = nodes.new("GeometryNodeSetMaterial")
    links.new(gin.outputs[0], to_points.inputs["Mesh"])
    links.new(radius.outputs["Attribute"], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], gout.inputs[0])
    return tree


def build_points_object(pred: PixelSource, name: str, *, step: int = 1,
                        material: bpy.types.Material | None = None, created: list | None = None,
                        arrays: dict[str, np.ndarray] | None = None,
                        prebuilt: bpy.types.Object | None = None) -> bpy.types.Object:
    """The point-cloud object (not linked to any collection; on 5.0 the conversion happens in a
    throw-away scene). `arrays`: `cloud_arrays(pred, step)` when already computed. `prebuilt`:
    a `prebuilt_cloud` of this grid, used when every grid pixel makes a point (the caller
    removes it otherwise)."""
    created = created if created is not None else []
    if arrays is None:
        arrays = cloud_arrays(pred, step, colors=prebuilt is None)
    if prebuilt is not None and arrays["full_grid"]:
        obj = prebuilt
        obj.name = obj.data.name = name
    else:
        if arrays["color"] is None:   # a full grid computed for a prebuild that did not fit
            image = None if pred.image is None else pred.image[arrays["rows"], arrays["cols"]]
            arrays = {**arrays, "color": point_colors(image, len(arrays["positions"]))}
        obj = _new_cloud_object(name, len(arrays["positions"]), arrays["color"], int(step), created)
    fill_cloud(obj.data, arrays)
    if material is not None:
        _set_material(obj, material)
    return obj


def _set_material(obj: bpy.types.Object, material: bpy.types.Material) -> None:
    """The cloud's material: on its data, and in 4.2 also in the Mesh to Points node group."""
    obj.data.materials.append(material)
    mod = obj.modifiers.get("UniK3D Points")
    if mod is not None and mod.node_group is not None:
        node = next(n for n in mod.node_group.nodes if n.bl_idname == "GeometryNodeSetMaterial")
        node.inputs["Material"].default_value = material


def prebuilt_cloud(name: str, image: np.ndarray, step: int, created: list) -> bpy.types.Object:
    """The cloud of a fully valid prediction of `image` (H×W×3 sRGB uint8) at `step`, before the
    prediction exists: one point per grid pixel, coloured, at the origin. `fill_cloud` (through
    `build_points_object(prebuilt=...)`) completes it."""
    h, w = image.shape[:2]
    rows, cols = sample_indices(h, step), sample_indices(w, step)
    pixels = subsample(image, rows, cols, step).reshape(-1, 3)
    return _new_cloud_object(name, len(pixels), point_colors(pixels, len(pixels)), int(step), created)


def fill_cloud(data, arrays: dict[str, np.ndarray]) -> None:
    """Positions, radius and confidence into a cloud (PointCloud, or the 4.2 vertex mesh). No
    `distance`: it is the length of the position, and nothing reads it."""
    set_attribute(data, "position", "FLOAT_VECTOR", "POINT", arrays["positions"], "vector")
    set_attribute(data, "radius", "FLOAT", "POINT", arrays["radius"])
    set_attribute(data, "confidence", "FLOAT", "POINT", arrays["confidence"])
    data.update_tag()


def _new_cloud_object(name: str, n: int, color: np.ndarray, step: int, created: list) -> bpy.types.Object:
    """A cloud object of n points at the origin with their colours (and zero radius, confidence
    so that every attribute exists before a conversion)."""
    mesh = bpy.data.meshes.new(name)
    created.append(mesh)
    mesh.vertices.add(n)
    set_attribute(mesh, COLOR_ATTRIBUTE, "FLOAT_COLOR", "POINT", color, "color")
    for attr in ("radius", "confidence"):
        mesh.attributes.new(attr, "FLOAT", "POINT")
    obj = bpy.data.objects.new(name, mesh)
    created.append(obj)
    obj["unik3d_points_step"] = int(step)
    if not compat.HAS_POINTCLOUD_CONVERT:
        tree = _points_node_group(f"{name} Points")
        created.append(tree)
        mod = obj.modifiers.new("UniK3D Points", "NODES")
        mod.node_group = tree
        return obj

    # Convert inside a throw-away scene: the operator needs a view layer, and this way it never
    # sees (or re-evaluates, or changes the selection of) anything in the user's scenes.
    tmp_scene = bpy.data.scenes.new("UniK3D convert")
    try:
        tmp_scene.collection.objects.link(obj)
        view_layer = tmp_scene.view_layers[0]
        with bpy.context.temp_override(scene=tmp_scene, view_layer=view_layer, active_object=obj,
                                       object=obj, selected_objects=[obj],
                                       selected_editable_objects=[obj]):
            result = bpy.ops.object.convert(target="POINTCLOUD", keep_original=False)
        if "FINISHED" not in result or obj.type != "POINTCLOUD":
            raise RuntimeError(f"converting {obj.name} to a point cloud failed")
    finally:
        if obj.name in tmp_scene.collection.objects:
            tmp_scene.collection.objects.unlink(obj)
        bpy.data.scenes.remove(tmp_scene)
    cloud = obj.data
    created.append(cloud)
    # The conversion leaves the vertex mesh behind (no users) and copies its selection flag.
    if mesh.users == 0:
        created.remove(mesh)
        bpy.data.meshes.remove(mesh)
    for junk in [a.name for a in cloud.attributes if a.name.startswith(".select")]:
        cloud.attributes.remove(cloud.attributes[junk])
    cloud.name = name
    return obj
