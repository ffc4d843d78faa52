"""Layout on a built rig: stand it on its floor (or level), set its scale from two points.

The maths is `floor.py` (numpy); this is the Blender side. The rig empty's children hold
camera-local geometry with identity local transforms, so placing the rig places everything;
scaling rescales the children's data about the camera (the rig's origin).

What was done is recorded on the rig: `unik3d_align` ("floor" | "level"), `unik3d_align_note`
(the sentence the operator and the CLI show), `unik3d_floor_plane` ([nx, ny, nz, h], OpenCV
camera frame, h = the camera height above it in the rig's units), `unik3d_floor_share` (inlier
share of the reliable points), `unik3d_camera_height`, and `unik3d_scale` (the product of all
scale changes since the build).
"""
from __future__ import annotations

from typing import Any

import bpy
import numpy as np
from mathutils import Matrix

from .. import validate
from ..errors import AddonError
from . import floor

_SCALED_ATTRIBUTES = ("radius", "distance")   # lengths stored on mesh/point attributes


def decide(fit: floor.FloorFit | None, align: str) -> tuple[str, str]:
    """("floor" | "level", the sentence saying why) for the requested `align`. `floor` without a
    usable plane is an error (nothing is built); `auto` then falls back to level."""
    if align == "level":
        return "level", "level rig (as asked)"
    if fit is not None and fit.found and fit.enough(0.0 if align == "floor" else floor.MIN_SUPPORT):
        return "floor", (f"floor found: camera {fit.height:.2f} m above it, {fit.share:.0%} of the "
                         f"points on it, tilted {fit.tilt_deg:.1f}° from the camera's up")
    why = (fit.reason if fit is not None and fit.reason else
           f"only {fit.share:.0%} of the points on the best plane" if fit is not None else "no points")
    if align == "floor":
        raise AddonError(f"no floor found in the prediction ({why}); use align auto or level, or "
                         "Set Floor from Selection afterwards")
    return "level", f"no floor found ({why}): level rig"


def _children(rig_obj: bpy.types.Object) -> list[bpy.types.Object]:
    return [o for o in bpy.data.objects if o.parent == rig_obj]


def _place(rig_obj: bpy.types.Object, matrix: np.ndarray) -> None:
    m = Matrix([list(map(float, row)) for row in matrix])
    rig_obj.matrix_world = m
    for child in _children(rig_obj):
        # Identity local transforms: a child's world matrix is the rig's (set now, not on the
        # next depsgraph update, so scripts see it at once).
        child.matrix_world = m @ child.matrix_parent_inverse @ child.matrix_basis


def place(rig_obj: bpy.types.Object, fit: floor.FloorFit | None, chosen: str, note: str) -> None:
    """Stand the rig on `fit` (`chosen` "floor", as `decide` chose it) or level it ("level"),
    and record the plane and `note` on the rig."""
    if chosen == "floor":
        _place(rig_obj, floor.rig_matrix(fit.normal, fit.height))
        rig_obj["unik3d_floor_plane"] = fit.as_plane()
        rig_obj["unik3d_floor_share"] = float(fit.share)
        rig_obj["unik3d_camera_height"] = float(fit.height)
    else:
        _place(rig_obj, floor.level_matrix())
        for key in ("unik3d_floor_plane", "unik3d_floor_share", "unik3d_camera_height"):
            if key in rig_obj:
                del rig_obj[key]
        if fit is not None and fit.found:
            rig_obj["unik3d_floor_candidate"] = fit.as_plane() + [float(fit.share)]
    rig_obj["unik3d_align"] = chosen
    rig_obj["unik3d_align_note"] = note


def rig_of(obj: Any) -> bpy.types.Object:
    """The UniK3D rig empty `obj` is (or belongs to)."""
    cur = obj
    while cur is not None:
        if cur.type == "EMPTY" and "unik3d_size" in cur:
            return cur
        cur = cur.parent
    name = getattr(obj, "name", None)
    raise AddonError(f"{name!r} is not part of a UniK3D reconstruction" if name else "nothing selected")


def selected_vertices(obj: Any) -> np.ndarray:
    """(N,3) rig-local (Blender camera-local) coordinates of the selected vertices of a mesh
    object, in Edit Mode or not."""
    if obj is None or getattr(obj, "type", None) != "MESH":
        raise AddonError("select vertices of a UniK3D mesh (Edit Mode) first"
                         if obj is None else f"{obj.name!r} is not a mesh: select vertices of the UniK3D mesh")
    if obj.mode == "EDIT":
        import bmesh
        bm = bmesh.from_edit_mesh(obj.data)
        co = np.array([tuple(v.co) for v in bm.verts if v.select], np.float64).reshape(-1, 3)
    else:
        n = len(obj.data.vertices)
        sel = np.zeros(n, bool)
        obj.data.vertices.foreach_get("select", sel)
        co = np.empty(n * 3, np.float32)
        obj.data.vertices.foreach_get("co", co)
        co = co.reshape(-1, 3)[sel].astype(np.float64)
    # Into the rig's frame (a child normally has an identity local transform).
    local = np.array(obj.matrix_local, np.float64)
    return co @ local[:3, :3].T + local[:3, 3]


def set_floor_from_selection(obj: Any) -> str:
    """Stand the rig of mesh `obj` on the plane through its selected vertices (≥ 3, not
    collinear); returns the note. Bad input changes nothing."""
    rig_obj = rig_of(obj)
    verts = selected_vertices(obj)
    if len(verts) < 3:
        raise AddonError(f"Set Floor from Selection needs at least 3 selected vertices, got {len(verts)}")
    try:
        fit = floor.plane_through(verts @ floor.CV_TO_BLENDER)   # camera-local → OpenCV (its own inverse)
    except ValueError as exc:
        raise AddonError(f"Set Floor from Selection: {exc}") from None
    note = (f"floor set from {len(verts)} vertices: camera {fit.height:.2f} m above it "
            f"(RMS off-plane {fit.rms * 100:.1f} cm)")
    place(rig_obj, fit, "floor", note)
    return note


def _scale_data(obj: bpy.types.Object, s: float, done: set) -> None:
    data = obj.data
    if data is None or data.name_full in done:
        return
    done.add(data.name_full)
    if obj.type == "CAMERA":
        data.clip_start *= s
        data.clip_end *= s
        return
    if obj.type not in ("MESH", "POINTCLOUD"):
        return
    attrs = data.attributes
    n = len(data.vertices) if obj.type == "MESH" else len(data.points)
    for name in ("position",) + _SCALED_ATTRIBUTES:
        attr = attrs.get(name)
        if attr is None or attr.data_type not in ("FLOAT", "FLOAT_VECTOR") or attr.domain != "POINT":
            continue
        width = 3 if attr.data_type == "FLOAT_VECTOR" else 1
        buf = np.empty(n * width, np.float32)
        key = "vector" if width == 3 else "value"
        attr.data.foreach_get(key, buf)
        attr.data.foreach_set(key, buf * np.float32(s))
    if obj.type == "MESH":
        data.update()
    else:
        data.update_tag()


def scale_rig(rig_obj: bpy.types.Object, factor: float) -> None:
    """Scale everything of the rig by `factor` about the camera: mesh, point cloud and ray-fan
    data, point radii, the camera's clip range. A floor-aligned rig keeps its floor where it is
    (the camera's height above it scales with the rest)."""
    factor = validate.check_scale(factor, "scale factor")
    children = _children(rig_obj)
    if any(m.type == "MESH_CACHE" for c in children for m in getattr(c, "modifiers", [])):
        raise AddonError(f"{rig_obj.name}: scaling a video shot (point cache) is not supported")
    done: set = set()
    for child in children:
        _scale_data(child, factor, done)
    plane = rig_obj.get("unik3d_floor_plane")
    if plane is not None:
        n_cv = np.array(plane[:3], np.float64)
        h = float(plane[3])
        mw = np.array(rig_obj.matrix_world, np.float64)
        up = mw[:3, :3] @ (floor.CV_TO_BLENDER @ n_cv)
        up /= np.linalg.norm(up)
        foot = mw[:3, 3] - h * up
        mw[:3, 3] = foot + factor * h * up
        _place(rig_obj, mw)
        rig_obj["unik3d_floor_plane"] = list(map(float, n_cv)) + [h * factor]
        rig_obj["unik3d_camera_height"] = h * factor
    rig_obj["unik3d_scale"] = float(rig_obj.get("unik3d_scale", 1.0)) * factor
    note = str(rig_obj.get("unik3d_align_note", ""))
    if note:
        height = rig_obj.get("unik3d_camera_height")
        rig_obj["unik3d_align_note"] = note + f"; scaled ×{factor:.4g}" + (
            f" (camera now {height:.2f} m above the floor)" if height is not None else "")


def set_scale_from_two_points(obj: Any, distance: float) -> float:
    """Rescale the rig of mesh `obj` so that its two selected vertices are `distance` metres
    apart; returns the factor applied. Bad input changes nothing."""
    distance = validate.check_scale(distance, "the real distance between the two points",
                                    validate.DISTANCE_RANGE)
    rig_obj = rig_of(obj)
    verts = selected_vertices(obj)
    if len(verts) != 2:
        raise AddonError(f"Set Scale from Two Points needs exactly 2 selected vertices, got {len(verts)}")
    now = float(np.linalg.norm(verts[1] - verts[0]))
    if now <= 1e-9:
        raise AddonError("Set Scale from Two Points: the two vertices coincide")
    factor = distance / now
    in_edit = obj.mode == "EDIT"
    if in_edit:
        # Edit Mode holds its own copy of the mesh: leave it so the scaled data is what remains.
        bpy.ops.object.mode_set(mode="OBJECT")
    scale_rig(rig_obj, factor)
    if in_edit:
        bpy.ops.object.mode_set(mode="EDIT")
    rig_obj["unik3d_scale_reference"] = [now * factor, distance]
    return factor
