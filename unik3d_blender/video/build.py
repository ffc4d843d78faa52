"""Blender objects of an animated shot: grid mesh driven by a PC2 cache, point cloud derived from
it, footage texture, camera (keyed per frame or locked).

- Mesh: fixed topology over the grid; a Mesh Cache modifier (PC2) moves its vertices each frame,
  then Geometry Nodes cut the faces across depth jumps — evaluated per frame from the positions
  (edge p–q is cut when |p − q| > Max Stretch · min(|p|, |q|) · |p̂ − q̂|, i.e. much longer than a
  camera-facing surface at the nearer distance would make it) — and store `distance`.
- Colours come from the footage itself: constant UVs into a movie (or image-sequence) texture whose
  image user follows the timeline exactly as the strip does.
- Point cloud: a second object whose Geometry Nodes read the evaluated mesh (Object Info) and turn
  its vertices into points (Mesh to Points, radius = distance × the pixel footprint), coloured from
  the same texture through a per-point `uv_point` attribute. Works on 4.2 and 5.0.
"""
from __future__ import annotations

import os

import bpy
import numpy as np

from .. import compat
from ..camera import rig
from ..geometry.mesh import DEFAULT_MAX_STRETCH, set_attribute
from . import pc2
from .grid import Grid

MESH_CACHE = "UniK3D Mesh Cache"
CUT = "UniK3D Cut"


def grid_mesh(name: str, grid: Grid, positions: np.ndarray, footprint: np.ndarray) -> bpy.types.Mesh:
    mesh = bpy.data.meshes.new(name)
    tris = grid.triangles()
    nv, nf = grid.n_vertices, len(tris)
    mesh.vertices.add(nv)
    set_attribute(mesh, "position", "FLOAT_VECTOR", "POINT", positions, "vector")
    if nf:
        mesh.loops.add(3 * nf)
        mesh.polygons.add(nf)
        set_attribute(mesh, ".corner_vert", "INT", "CORNER", tris, "value")
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    mesh.update(calc_edges=True)
    uv = grid.uv()
    layer = mesh.uv_layers.new(name="UVMap")
    if nf:
        set_attribute(mesh, layer.name, "FLOAT2", "CORNER", uv[tris.ravel()], "vector")
    set_attribute(mesh, "uv_point", "FLOAT2", "POINT", uv, "vector")
    set_attribute(mesh, "footprint", "FLOAT", "POINT", footprint, "value")
    return mesh


def _socket(tree, name: str, in_out: str, socket_type: str, default=None):
    sock = tree.interface.new_socket(name, in_out=in_out, socket_type=socket_type)
    if default is not None:
        sock.default_value = default
    return sock


def cut_node_group(name: str, max_stretch: float = DEFAULT_MAX_STRETCH) -> bpy.types.NodeTree:
    """Per-frame discontinuity cut and a `distance` attribute, from the deformed positions."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    _socket(tree, "Geometry", "INPUT", "NodeSocketGeometry")
    sock = _socket(tree, "Max Stretch", "INPUT", "NodeSocketFloat", float(max_stretch))
    sock.min_value = 1.0
    sock.description = "Edges this many times longer than a camera-facing surface's are cut"
    _socket(tree, "Geometry", "OUTPUT", "NodeSocketGeometry")
    n, links = tree.nodes, tree.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    ev = n.new("GeometryNodeInputMeshEdgeVertices")

    def vmath(op, *inputs):
        node = n.new("ShaderNodeVectorMath")
        node.operation = op
        for i, src in enumerate(inputs):
            links.new(src, node.inputs[i])
        return node

    def math(op, a, b):
        node = n.new("ShaderNodeMath")
        node.operation = op
        links.new(a, node.inputs[0])
        links.new(b, node.inputs[1])
        return node.outputs[0]

    p1, p2 = ev.outputs["Position 1"], ev.outputs["Position 2"]
    length = vmath("DISTANCE", p1, p2).outputs["Value"]
    chord = vmath("DISTANCE", vmath("NORMALIZE", p1).outputs["Vector"],
                  vmath("NORMALIZE", p2).outputs["Vector"]).outputs["Value"]
    nearer = math("MINIMUM", vmath("LENGTH", p1).outputs["Value"], vmath("LENGTH", p2).outputs["Value"])
    allowed = math("MULTIPLY", math("MULTIPLY", nearer, chord), gin.outputs[1])
    cmp = n.new("FunctionNodeCompare")
    cmp.data_type = "FLOAT"
    cmp.operation = "GREATER_THAN"
    links.new(length, cmp.inputs[0])
    links.new(allowed, cmp.inputs[1])
    delete = n.new("GeometryNodeDeleteGeometry")
    delete.domain = "EDGE"
    delete.mode = "EDGE_FACE"
    links.new(gin.outputs[0], delete.inputs["Geometry"])
    links.new(cmp.outputs["Result"], delete.inputs["Selection"])
    pos = n.new("GeometryNodeInputPosition")
    store = n.new("GeometryNodeStoreNamedAttribute")
    store.data_type = "FLOAT"
    store.domain = "POINT"
    store.inputs["Name"].default_value = "distance"
    links.new(delete.outputs["Geometry"], store.inputs["Geometry"])
    links.new(vmath("LENGTH", pos.outputs["Position"]).outputs["Value"], store.inputs["Value"])
    links.new(store.outputs["Geometry"], gout.inputs[0])
    return tree


def points_node_group(name: str, mesh_obj: bpy.types.Object,
                      material: bpy.types.Material | None) -> bpy.types.NodeTree:
    """Points at the evaluated (animated) mesh's vertices, radius = distance × footprint."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    _socket(tree, "Geometry", "INPUT", "NodeSocketGeometry")
    _socket(tree, "Geometry", "OUTPUT", "NodeSocketGeometry")
    n, links = tree.nodes, tree.links
    gin, gout = n.new("NodeGroupInput"), n.new("NodeGroupOutput")
    info = n.new("GeometryNodeObjectInfo")
    info.transform_space = "ORIGINAL"
    info.inputs["Object"].default_value = mesh_obj
    to_points = n.new("GeometryNodeMeshToPoints")
    to_points.mode = "VERTICES"
    foot = n.new("GeometryNodeInputNamedAttribute")
    foot.data_type = "FLOAT"
    foot.inputs["Name"].default_value = "footprint"
    pos = n.new("GeometryNodeInputPosition")
    length = n.new("ShaderNodeVectorMath")
    length.operation = "LENGTH"
    links.new(pos.outputs["Position"], length.inputs[0])
    radius = n.new("ShaderNodeMath")
    radius.operation = "MULTIPLY"
    links.new(length.outputs["Value"], radius.inputs[0])
    links.new(foot.outputs["Attribute"], radius.inputs[1])
    links.new(info.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(radius.outputs[0], to_points.inputs["Radius"])
    set_mat = n.new("GeometryNodeSetMaterial")
    set_mat.inputs["Material"].default_value = material
    links.new(to_points.outputs["Points"], set_mat.inputs["Geometry"])
    links.new(set_mat.outputs["Geometry"], gout.inputs[0])
    del gin
    return tree


def footage_image(texture: dict) -> bpy.types.Image:
    """The movie / image-sequence datablock the footage material shows."""
    path = texture["path"]
    image = bpy.data.images.load(path, check_existing=True)
    if texture.get("source") == "SEQUENCE":
        image.source = "SEQUENCE"
    image.colorspace_settings.name = "sRGB"
    return image


def set_image_user(iuser, texture: dict) -> None:
    """Make an image user show, at timeline frame t, the source frame the strip shows there."""
    if texture.get("source") == "FILE":
        return
    # Blender caps frame counts (MAXFRAME); an unknown clip length is given as "very long".
    iuser.frame_duration = min(int(texture["frame_duration"]), 1_048_574)
    iuser.frame_start = int(texture["frame_start"])
    iuser.frame_offset = int(texture["frame_offset"])
    iuser.use_cyclic = False
    iuser.use_auto_refresh = True


def footage_material(name: str, image: bpy.types.Image, texture: dict, uv_attribute: str | None
                     ) -> bpy.types.Material:
    """Emission of the footage (the plate exactly as shot) through the UV map or a point
    attribute holding the UVs."""
    mat = bpy.data.materials.new(name)
    compat.enable_nodes(mat)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    if uv_attribute is None:
        uv = nodes.new("ShaderNodeUVMap")
        uv.uv_map = "UVMap"
        uv_socket = uv.outputs["UV"]
    else:
        uv = nodes.new("ShaderNodeAttribute")
        uv.attribute_type = "GEOMETRY"
        uv.attribute_name = uv_attribute
        uv_socket = uv.outputs["Vector"]
    uv.location = (-500, 0)
    tex = nodes.new("ShaderNodeTexImage")
    tex.name = tex.label = "Footage"
    tex.image = image
    tex.extension = "EXTEND"
    tex.location = (-250, 0)
    set_image_user(tex.image_user, texture)
    emission = nodes.new("ShaderNodeEmission")
    emission.location = (100, 0)
    links.new(uv_socket, tex.inputs["Vector"])
    links.new(tex.outputs["Color"], emission.inputs["Color"])
    links.new(emission.outputs["Emission"], out.inputs["Surface"])
    return mat


def attach_cache(obj: bpy.types.Object, path: str, first_frame: int, step: int) -> None:
    mod = obj.modifiers.get(MESH_CACHE) or obj.modifiers.new(MESH_CACHE, "MESH_CACHE")
    mod.cache_format = "PC2"
    mod.filepath = path
    mod.time_mode = "FRAME"
    mod.play_mode = "SCENE"
    mod.deform_mode = "OVERWRITE"
    mod.interpolation = "LINEAR"
    mod.forward_axis, mod.up_axis = "POS_Y", "POS_Z"  # identity: the cache is camera-local
    mod.frame_start, mod.frame_scale = pc2.modifier_timing(first_frame, step)


def build_objects(name: str, grid: Grid, positions: np.ndarray, footprint: np.ndarray,
                  texture: dict, cache_path: str, first_frame: int, step: int, scene,
                  outputs: tuple[str, ...] = ("mesh", "points", "camera"),
                  max_stretch: float = DEFAULT_MAX_STRETCH, created: list | None = None) -> dict:
    """Collection + rig + mesh (+ points, camera) for a shot. Returns {"collection", "rig",
    "mesh", "points", "camera"} (absent outputs missing). Datablocks made go to `created`."""
    created = created if created is not None else []
    coll = rig.new_collection(name, scene, created)
    rig_obj = rig.new_rig_empty(f"{name} Rig", coll, created)
    objects: dict = {"collection": coll, "rig": rig_obj}
    image = footage_image(texture)
    mesh = grid_mesh(f"{name} Mesh", grid, positions, footprint)
    created.append(mesh)
    mesh.materials.append(footage_material(f"{name} Footage", image, texture, None))
    created.append(mesh.materials[0])
    mesh_obj = bpy.data.objects.new(f"{name} Mesh", mesh)
    created.append(mesh_obj)
    attach_cache(mesh_obj, cache_path, first_frame, step)
    tree = cut_node_group(f"{name} Cut", max_stretch)
    created.append(tree)
    mod = mesh_obj.modifiers.new(CUT, "NODES")
    mod.node_group = tree
    # Custom properties hold the absolute path: it identifies the shot however the modifier's
    # path is written (relative once the .blend is saved).
    mesh_obj["unik3d_video_cache"] = _absolute(cache_path)
    rig.attach(mesh_obj, rig_obj, coll)
    if "mesh" not in outputs:
        # The points still derive from the mesh: keep it, hidden.
        mesh_obj.hide_render = True
        mesh_obj.hide_viewport = True
    objects["mesh"] = mesh_obj
    if "points" in outputs:
        mat = footage_material(f"{name} Points Footage", image, texture, "uv_point")
        created.append(mat)
        pts_mesh = bpy.data.meshes.new(f"{name} Points")
        created.append(pts_mesh)
        pts_mesh.materials.append(mat)
        pts = bpy.data.objects.new(f"{name} Points", pts_mesh)
        created.append(pts)
        ptree = points_node_group(f"{name} Points", mesh_obj, mat)
        created.append(ptree)
        pts.modifiers.new("UniK3D Points", "NODES").node_group = ptree
        rig.attach(pts, rig_obj, coll)
        objects["points"] = pts
    if "camera" in outputs:
        data = bpy.data.cameras.new(f"{name} Camera")
        created.append(data)
        data.sensor_fit = "AUTO"
        data.sensor_width = 36.0
        data.clip_start = 0.01
        data.clip_end = 1000.0
        # The plate behind the reconstruction when looking through the camera, in sync.
        bg = data.background_images.new()
        bg.source = "IMAGE"
        bg.image = image
        set_image_user(bg.image_user, texture)
        data.show_background_images = True
        cam = bpy.data.objects.new(f"{name} Camera", data)
        created.append(cam)
        rig.attach(cam, rig_obj, coll)
        objects["camera"] = cam
    coll["unik3d_video_cache"] = _absolute(cache_path)
    return objects


def _absolute(path: str) -> str:
    return os.path.normpath(bpy.path.abspath(path))


LENS_KEYS = ("lens", "shift_x", "shift_y")


def apply_lens(camera_data, lens: dict, frame: int | None = None) -> None:
    """Set (and key at `frame`, when given) the camera's lens and shift from a
    `camera_fit.fit_pinhole` result; the sensor is set, not keyed."""
    camera_data.sensor_fit = lens.get("sensor_fit", "AUTO")
    camera_data.sensor_width = float(lens.get("sensor_width", 36.0))
    if "sensor_height" in lens:
        camera_data.sensor_height = float(lens["sensor_height"])
    for key in LENS_KEYS:
        setattr(camera_data, key, float(lens[key]))
        if frame is not None:
            camera_data.keyframe_insert(key, frame=frame)


def clear_lens_keys(camera_data) -> None:
    ad = camera_data.animation_data
    if ad is not None and ad.action is not None:
        camera_data.animation_data_clear()


def find_objects(cache_path: str) -> dict | None:
    """The objects of an earlier run on the same cache (to resume into), or None."""
    cache_path = _absolute(cache_path)
    for coll in bpy.data.collections:
        if _absolute(coll.get("unik3d_video_cache") or "") != cache_path:
            continue
        found: dict = {"collection": coll}
        for obj in coll.objects:
            if obj.type == "EMPTY" and obj.parent is None:
                found["rig"] = obj
            elif obj.get("unik3d_video_cache") == cache_path:
                found["mesh"] = obj
            elif obj.type == "CAMERA":
                found["camera"] = obj
            elif obj.type in {"MESH", "POINTCLOUD"} and "UniK3D Points" in obj.modifiers:
                found["points"] = obj
        if "mesh" in found:
            return found
    return None


def relative_path(path: str, blend_dir: str | None) -> str:
    """`//`-relative path when the .blend's folder is known (so a shot folder can move)."""
    if not blend_dir:
        return path
    try:
        rel = os.path.relpath(path, blend_dir)
    except ValueError:  # another drive on Windows
        return path
    return "//" + rel.replace(os.sep, "/")
