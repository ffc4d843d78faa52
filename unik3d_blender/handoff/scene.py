"""A reconstruction (a photo's or a shot's collection) as one USD or Alembic scene, through
Blender's own exporters, with what they miss added:

* the camera: a pinhole stays itself; a fisheye (or the exact rig) is written as the pinhole its
  ST-maps undistort to, a panorama is left out (USD and Alembic cameras are pinholes); each is
  said in a note;
* USD: metres (`metersPerUnit = 1`: the scene's unit scale is held at 1 while exporting, since
  the reconstruction is metric in Blender units), Z or Y up (the exporter's own conversion), the
  mesh with its UVs and the photo as a UsdPreviewSurface texture, point clouds as
  `UsdGeomPoints` with widths and `primvars:displayColor` (a temporary `displayColor` attribute:
  the exporter writes `Color` under its own name only). Where the exporter writes no point
  clouds (Blender 4.2 LTS) the static clouds are added to its text output (`usda.py`), so there
  .usda and .usd (text) are written and .usdc is refused;
* Alembic: Y up (Blender's exporter always converts); the exporter has no point-cloud writer,
  so a static cloud goes in as the vertices of a face-less mesh (what Houdini reads as points;
  the mesh writer writes no per-point colours). Its particle writer was tried and dropped:
  Blender spreads vertex-emitted particles with a float rounding drift, so beyond a few
  thousand points some land twice on one vertex and others on none;
* a shot: the animated camera and rig, the mesh baked from its point cache into one sample per
  frame, the fused cloud and mesh when made. The shot's per-frame cloud is its mesh's vertices
  (not written twice). A movie plate is no USD texture: the shot's mesh gets its material
  without the footage.

Everything goes to a scratch file beside the target, renamed at the end; textures the USD
exporter wrote for a failed export are removed again; the scene is restored either way.
"""
from __future__ import annotations

import os
import tempfile
from typing import Any, Iterable

import numpy as np

from .. import validate
from ..errors import AddonError

FORMATS = {".usd": "usd", ".usda": "usd", ".usdc": "usd", ".abc": "abc"}


def scene_format(path: str | os.PathLike) -> str:
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in FORMATS:
        raise AddonError(f"{os.fspath(path)}: the scene export must end in .usd, .usda, .usdc or .abc "
                         f"(got {ext or 'no extension'})")
    return FORMATS[ext]


def check_target(path: str | os.PathLike, up_axis: str | None = None) -> tuple[str, str, str]:
    """(absolute path, "usd" | "abc", the up axis used) for a scene export, before any work:
    the ending, the folder, and the up axis (Alembic is Y up: asking for Z is refused)."""
    kind = scene_format(path)
    path = validate.check_output_file(path, "scene export", tuple(FORMATS))
    if kind == "abc":
        if up_axis is not None and validate.check_up_axis(up_axis) != "Y":
            raise AddonError(f"{path}: Alembic files are Y up (Blender's exporter converts); use up "
                             "axis Y, or a .usd file for Z up")
        return path, kind, "Y"
    return path, kind, validate.check_up_axis(up_axis or "Z")


def check_points(path: str, has_points: bool) -> None:
    """Refuse, before any work, what this Blender cannot write: .usdc point clouds on 4.2."""
    from .. import compat
    if has_points and not compat.USD_EXPORTS_POINTS and path.lower().endswith(".usdc"):
        raise AddonError(f"{path}: this Blender's USD exporter writes no point clouds, and UniK3D adds "
                         "them to text layers only: export .usda or .usd, or leave the points out")


# -- what is in a reconstruction ---------------------------------------------------------------
def is_cloud(obj) -> bool:
    return obj.type == "POINTCLOUD" or (obj.type == "MESH" and obj.modifiers.get("UniK3D Points") is not None)


def _follows_mesh(obj) -> bool:
    """A shot's per-frame cloud: Geometry Nodes that read the animated mesh."""
    mod = obj.modifiers.get("UniK3D Points")
    tree = getattr(mod, "node_group", None)
    return tree is not None and any(n.bl_idname == "GeometryNodeObjectInfo" for n in tree.nodes)


def members(collection) -> list:
    """The objects to export: the collection's, less the ray fan (a viewport aid)."""
    return [o for o in collection.all_objects if "unik3d_ray_fan_distance" not in o]


def _animated(objects: Iterable) -> bool:
    for obj in objects:
        for idb in (obj, getattr(obj, "data", None)):
            ad = getattr(idb, "animation_data", None)
            if ad is not None and ad.action is not None:
                return True
        if obj.constraints or any(m.type == "MESH_CACHE" for m in obj.modifiers):
            return True
    return False


def cloud_arrays(obj) -> dict[str, np.ndarray]:
    """A static cloud's points (object-local), radius, linear RGB and confidence."""
    data = obj.data
    n = len(data.points) if obj.type == "POINTCLOUD" else len(data.vertices)
    out: dict[str, np.ndarray] = {}
    pos = np.empty(3 * n, np.float32)
    (data.points if obj.type == "POINTCLOUD" else data.vertices).foreach_get("co", pos)
    out["positions"] = pos.reshape(-1, 3)
    for name, key, width in (("radius", "value", 1), ("confidence", "value", 1), ("Color", "color", 4)):
        attr = data.attributes.get(name)
        if attr is not None and attr.domain == "POINT" and len(attr.data) == n:
            buf = np.empty(width * n, np.float32)
            attr.data.foreach_get(key, buf)
            out[name] = buf.reshape(n, width) if width > 1 else buf
    return out


# -- temporary changes, all undone --------------------------------------------------------------
class _Changes:
    def __init__(self) -> None:
        self.undo: list = []

    def set(self, owner, attr: str, value) -> None:
        old = getattr(owner, attr)
        self.undo.append(lambda: setattr(owner, attr, old))
        setattr(owner, attr, value)

    def later(self, fn) -> None:
        self.undo.append(fn)

    def restore(self) -> None:
        while self.undo:
            try:
                self.undo.pop()()
            except (ReferenceError, RuntimeError):   # a datablock already gone
                pass


_LENS_WORDS = {"FISHEYE_EQUIDISTANT": "an equidistant fisheye", "FISHEYE_EQUISOLID": "an equisolid fisheye",
               "FISHEYE_LENS_POLYNOMIAL": "a polynomial fisheye"}


def _pinhole_camera(cam, width: int, height: int, changes: _Changes) -> str | None:
    """Make `cam` a pinhole for the export when it is not one; the note to say, or None when it
    is one. Returns "" when the camera has no pinhole (a panorama): leave it out."""
    import bpy

    from .lens import export_pinhole, pinhole_props
    from .photo import camera_lens
    data = cam.data
    if data.type == "PERSP":
        return None
    props, rays = camera_lens(cam, width, height)
    pinhole = export_pinhole(props, width, height, rays)
    if props.get("type") == "PERSP":
        kind = "the exact OSL rig over a pinhole fit"
    else:
        kind = _LENS_WORDS.get(props.get("panorama_type"), "a fisheye")
    if pinhole is None:
        return ""
    name = data.name
    changes.set(data, "name", name + " (exact)")       # undone after the stand-in is gone
    tmp = bpy.data.cameras.new(name)
    changes.later(lambda: bpy.data.cameras.remove(tmp))
    for key, value in pinhole_props(pinhole).items():
        if key != "type":
            setattr(tmp, key, value)
    tmp.clip_start, tmp.clip_end = data.clip_start, data.clip_end
    changes.set(cam, "data", tmp)
    return (f"camera {cam.name!r} is {kind}: written as the pinhole its ST-maps undistort to "
            f"({tmp.lens:.2f} mm on a {tmp.sensor_width:.0f} mm film back, shift {tmp.shift_x:+.4f}, "
            f"{tmp.shift_y:+.4f}); undistort the plate with the ST-maps to match it")


def _render_size(rig_obj, scene, changes: _Changes) -> tuple[int, int]:
    size = rig_obj.get("unik3d_size") if rig_obj is not None else None
    w, h = (int(size[0]), int(size[1])) if size else (scene.render.resolution_x, scene.render.resolution_y)
    for attr, value in (("resolution_x", w), ("resolution_y", h), ("resolution_percentage", 100),
                        ("pixel_aspect_x", 1.0), ("pixel_aspect_y", 1.0)):
        changes.set(scene.render, attr, value)
    return w, h


def _select(objects: list, view_layer, changes: _Changes) -> None:
    before = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active

    def undo() -> None:
        for o in view_layer.objects:
            o.select_set(o in before)
        view_layer.objects.active = active

    changes.later(undo)
    for o in before:
        o.select_set(False)
    for o in objects:
        if view_layer.objects.get(o.name) is not None:
            o.select_set(True)
    view_layer.objects.active = objects[0] if objects else None


def _frame(scene, frame: int, changes: _Changes) -> None:
    old = scene.frame_current
    changes.later(lambda: scene.frame_set(old))
    scene.frame_set(int(frame))


def _op_kwargs(op, **wanted) -> dict:
    """Only the options this Blender's operator has."""
    props = op.get_rna_type().properties
    return {k: v for k, v in wanted.items() if k in props}


# -- USD ------------------------------------------------------------------------------------------
def _display_colors(clouds: list, changes: _Changes) -> None:
    for obj in clouds:
        if obj.type != "POINTCLOUD" or "displayColor" in obj.data.attributes:
            continue
        arrays = cloud_arrays(obj)
        if "Color" not in arrays:
            continue
        attr = obj.data.attributes.new("displayColor", "FLOAT_VECTOR", "POINT")
        attr.data.foreach_set("vector", np.ascontiguousarray(arrays["Color"][:, :3]).ravel())
        data = obj.data
        changes.later(lambda data=data: data.attributes.remove(data.attributes["displayColor"]))


def _usd(tmp: str, objects: list, clouds: list, animated: bool, up: str, scene, notes: list) -> None:
    import bpy

    from .. import compat
    from . import usda
    changes = _Changes()
    try:
        if any(_follows_mesh(c) for c in clouds):
            # Blender writes it as an empty prim: leave it out, the mesh carries its points.
            objects = [o for o in objects if not _follows_mesh(o)]
            notes.append("the shot's per-frame point cloud is not written separately: it is the "
                         "animated mesh's vertices")
        static = [c for c in clouds if not _follows_mesh(c)]
        text_clouds = [] if compat.USD_EXPORTS_POINTS else static
        if text_clouds:
            objects = [o for o in objects if o not in text_clouds]
        else:
            _display_colors(static, changes)
        _select(objects, bpy.context.view_layer, changes)
        op = bpy.ops.wm.usd_export
        kwargs = _op_kwargs(
            op, selected_objects_only=True, visible_objects_only=True, export_animation=animated,
            export_materials=True, generate_preview_surface=True, export_uvmaps=True,
            export_normals=True, export_mesh_colors=True, export_textures=True,
            export_textures_mode="NEW", overwrite_textures=True, relative_paths=True,
            export_points=True, export_custom_properties=True, evaluation_mode="RENDER",
            convert_orientation=up == "Y", export_global_forward_selection="NEGATIVE_Z",
            export_global_up_selection="Y", convert_scene_units="METERS", meters_per_unit=1.0)
        result = op(filepath=tmp, **kwargs)
        if "FINISHED" not in result or not os.path.getsize(tmp):
            raise AddonError("Blender's USD exporter wrote nothing")
    finally:
        changes.restore()
    if text_clouds:
        with open(tmp, encoding="utf-8") as fh:
            text = fh.read()
        for obj in text_clouds:
            a = cloud_arrays(obj)
            radius = a.get("radius", np.full(len(a["positions"]), 0.005, np.float32))
            colors = a["Color"][:, :3] if "Color" in a else None
            extra = {"confidence": a["confidence"]} if "confidence" in a else None
            text = usda.insert_in_root(text, usda.points_prim(
                obj.name, np.array(obj.matrix_world), a["positions"], 2.0 * radius, colors, extra))
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
        notes.append(f"{len(text_clouds)} point cloud(s) written as UsdGeomPoints by UniK3D (this "
                     "Blender's USD exporter writes none)")


# -- Alembic ----------------------------------------------------------------------------------------
def _vertex_cloud(cloud, scene, changes: _Changes):
    """A face-less mesh of `cloud`'s points in its place, for Alembic."""
    import bpy
    a = cloud_arrays(cloud)
    me = bpy.data.meshes.new(cloud.name)
    changes.later(lambda: bpy.data.meshes.remove(me))
    me.vertices.add(len(a["positions"]))
    me.vertices.foreach_set("co", np.ascontiguousarray(a["positions"], np.float32).ravel())
    me.update()
    name = cloud.name
    changes.set(cloud, "name", name + " (points)")
    ob = bpy.data.objects.new(name, me)
    changes.later(lambda: bpy.data.objects.remove(ob))
    scene.collection.objects.link(ob)
    ob.parent = cloud.parent
    ob.matrix_parent_inverse = cloud.matrix_parent_inverse.copy()
    ob.matrix_basis = cloud.matrix_basis.copy()
    return ob


def _abc(tmp: str, objects: list, clouds: list, frames: tuple[int, int], scene, notes: list) -> None:
    import bpy
    changes = _Changes()
    try:
        static = [c for c in clouds if not _follows_mesh(c)]
        if any(_follows_mesh(c) for c in clouds):
            notes.append("the shot's per-frame point cloud is not written separately: it is the "
                         "animated mesh's vertices")
        _frame(scene, frames[0], changes)
        stand_ins = [_vertex_cloud(c, scene, changes) for c in static]
        if stand_ins:
            notes.append(f"{len(stand_ins)} point cloud(s) as the vertices of a face-less mesh, without "
                         "colours (Blender's Alembic exporter has no point-cloud writer)")
        chosen = [o for o in objects if o not in clouds] + stand_ins
        _select(chosen, bpy.context.view_layer, changes)
        op = bpy.ops.wm.alembic_export
        kwargs = _op_kwargs(op, selected=True, visible_objects_only=True, start=frames[0], end=frames[1],
                            flatten=False, uvs=True, packuv=False, normals=True, vcolors=False,
                            export_particles=True, export_hair=False, export_custom_properties=True,
                            evaluation_mode="RENDER", init_scene_frame_range=False,
                            global_scale=1.0, as_background_job=False)
        result = op(filepath=tmp, **kwargs)
        if "FINISHED" not in result or not os.path.getsize(tmp):
            raise AddonError("Blender's Alembic exporter wrote nothing")
    finally:
        changes.restore()


# -- the export -----------------------------------------------------------------------------------
def export_scene(path: str | os.PathLike, collection, *, scene=None, up_axis: str | None = None,
                 frame_range: tuple[int, int] | None = None) -> list[str]:
    """Write the objects of `collection` (a reconstruction's: rig, camera, mesh, clouds, a shot's
    fused cloud and mesh) to `path` (.usd, .usda, .usdc, .abc); returns the notes to show.
    `frame_range`: the frames of an animated export (default the scene's, when anything in the
    collection is animated; else the current frame)."""
    import bpy

    from .. import compat
    path, kind, up = check_target(path, up_axis)
    scene = scene or bpy.context.scene
    objects = members(collection)
    if not objects:
        raise AddonError(f"collection {collection.name!r} has nothing to export")
    clouds = [o for o in objects if is_cloud(o)]
    check_points(path, bool(clouds))
    animated = _animated(objects)
    frames = tuple(frame_range) if frame_range else (
        (scene.frame_start, scene.frame_end) if animated else (scene.frame_current, scene.frame_current))
    folder = os.path.dirname(path)
    ext = os.path.splitext(path)[1].lower()
    if kind == "usd" and ext == ".usd" and not compat.USD_EXPORTS_POINTS and clouds:
        ext = ".usda"   # a text layer, which a .usd file may hold
    textures = os.path.join(folder, "textures")
    had_textures = os.path.isdir(textures)
    before = set(os.listdir(textures)) if had_textures else set()
    notes: list[str] = []
    try:
        fd, tmp = tempfile.mkstemp(prefix=".unik3d_scene_", suffix=ext, dir=folder)
        os.close(fd)
    except OSError as exc:
        raise AddonError(f"{path}: cannot write the scene export there ({exc.strerror or exc})") from None
    changes = _Changes()
    ok = False
    try:
        rig_obj = next((o for o in objects if o.type == "EMPTY" and o.parent is None), None)
        changes.set(scene.unit_settings, "scale_length", 1.0)
        w, h = _render_size(rig_obj, scene, changes)
        _frame(scene, scene.frame_current, changes)
        for cam in [o for o in objects if o.type == "CAMERA"]:
            note = _pinhole_camera(cam, w, h, changes)
            if note == "":
                objects = [o for o in objects if o is not cam]
                notes.append(f"camera {cam.name!r} is a panorama: USD and Alembic cameras are pinholes, "
                             "so it is left out")
            elif note:
                notes.append(note)
        bpy.context.view_layer.update()
        if kind == "usd":
            _usd(tmp, objects, clouds, animated, up, scene, notes)
        else:
            _abc(tmp, objects, clouds, (int(frames[0]), int(frames[1])), scene, notes)
        os.replace(tmp, path)
        os.chmod(path, 0o666 & ~_umask())   # mkstemp made it private
        ok = True
    except RuntimeError as exc:
        raise AddonError(f"{path}: the scene export failed ({str(exc).strip().splitlines()[-1]})") from None
    finally:
        changes.restore()
        if os.path.exists(tmp):
            os.remove(tmp)
        if not ok and os.path.isdir(textures):
            for name in set(os.listdir(textures)) - before:
                os.remove(os.path.join(textures, name))
            if not had_textures and not os.listdir(textures):
                os.rmdir(textures)
    return notes


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def collection_of(obj: Any):
    """The reconstruction collection an object (its rig or one of its parts) belongs to."""
    for coll in getattr(obj, "users_collection", ()):
        if coll.get("unik3d_video_cache") or any("unik3d_size" in o for o in coll.objects):
            return coll
    raise AddonError(f"{getattr(obj, 'name', obj)!r} is not part of a UniK3D reconstruction")
