"""Write a reconstruction to PLY (points, or the mesh) and binary glTF (.glb), from the Blender
objects as evaluated (so the mesh is the one with the depth-jump faces removed).

Frames: PLY is in Blender world coordinates (metres, Z up, the camera looking along +Y). glTF is
Y-up with cameras looking along −Z, which is exactly the rig's camera-local frame, so the .glb
holds camera-local geometry and a camera at the origin.
"""
from __future__ import annotations

import json
import math
import os
import struct

import bpy
import numpy as np

from ..errors import AddonError
from .materials import linear_to_srgb_u8


def _read(attrs, name: str, width: int, n: int, prop: str) -> np.ndarray | None:
    attr = attrs.get(name)
    if attr is None:
        return None
    buf = np.empty(n * width, np.float32)
    attr.data.foreach_get(prop, buf)
    return buf.reshape(n, width) if width > 1 else buf


def _evaluated(obj: bpy.types.Object):
    depsgraph = bpy.context.evaluated_depsgraph_get()
    return obj.evaluated_get(depsgraph)


def point_data(obj: bpy.types.Object) -> dict[str, np.ndarray]:
    """Camera-local positions, linear RGBA colour and confidence of a point-cloud object (a
    POINTCLOUD, or on 4.2 the evaluated Mesh to Points geometry)."""
    ev = _evaluated(obj)
    data = ev.data
    if ev.type == "POINTCLOUD":
        n = len(data.points)
    else:
        # 4.2: the modifier's points are the mesh vertices, with the same attributes.
        data = obj.data
        n = len(data.vertices)
    pos = _read(data.attributes, "position", 3, n, "vector")
    from .points import COLOR_ATTRIBUTE
    color = _read(data.attributes, COLOR_ATTRIBUTE, 4, n, "color")
    conf = _read(data.attributes, "confidence", 1, n, "value")
    return {"positions": pos, "color": color if color is not None else np.full((n, 4), 0.6, np.float32),
            "confidence": conf if conf is not None else np.zeros(n, np.float32)}


def mesh_data(obj: bpy.types.Object) -> dict[str, np.ndarray]:
    """Camera-local vertices, triangles and per-vertex UVs of the evaluated mesh."""
    mesh = _evaluated(obj).data
    nv = len(mesh.vertices)
    pos = _read(mesh.attributes, "position", 3, nv, "vector")
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    tris = np.empty(nt * 3, np.int32)
    mesh.loop_triangles.foreach_get("vertices", tris)
    loops = np.empty(nt * 3, np.int32)
    mesh.loop_triangles.foreach_get("loops", loops)
    uv = np.zeros((nv, 2), np.float32)
    if mesh.uv_layers:
        corner_uv = np.empty(len(mesh.loops) * 2, np.float32)
        mesh.uv_layers[0].data.foreach_get("uv", corner_uv)
        uv[tris] = corner_uv.reshape(-1, 2)[loops]   # one pixel per vertex: any corner will do
    return {"positions": pos, "triangles": tris.reshape(-1, 3), "uv": uv}


def _world(obj: bpy.types.Object, local: np.ndarray) -> np.ndarray:
    m = np.array(obj.matrix_world, dtype=np.float64)
    return (local @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def _check_target(path: str) -> None:
    folder = os.path.dirname(os.path.abspath(path)) or "."
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} does not exist")


def write_ply(path: str, obj: bpy.types.Object) -> int:
    """Binary little-endian PLY in world coordinates: a point cloud with colour and confidence,
    or a mesh with faces. Returns the number of vertices written."""
    _check_target(path)
    is_mesh = obj.type == "MESH" and not obj.modifiers.get("UniK3D Points")
    if is_mesh:
        data = mesh_data(obj)
        pos = _world(obj, data["positions"])
        tris = data["triangles"]
        header = ["ply", "format binary_little_endian 1.0", "comment UniK3D mesh, Blender world frame (m, Z up)",
                  f"element vertex {len(pos)}", "property float x", "property float y", "property float z",
                  "property float s", "property float t",
                  f"element face {len(tris)}", "property list uchar int vertex_indices", "end_header"]
        vert = np.empty(len(pos), dtype=[("p", "<f4", 3), ("uv", "<f4", 2)])
        vert["p"], vert["uv"] = pos, data["uv"]
        face = np.empty(len(tris), dtype=[("n", "u1"), ("v", "<i4", 3)])
        face["n"], face["v"] = 3, tris
        blobs = [vert.tobytes(), face.tobytes()]
    else:
        data = point_data(obj)
        pos = _world(obj, data["positions"])
        header = ["ply", "format binary_little_endian 1.0", "comment UniK3D points, Blender world frame (m, Z up)",
                  f"element vertex {len(pos)}", "property float x", "property float y", "property float z",
                  "property uchar red", "property uchar green", "property uchar blue",
                  "property float confidence", "end_header"]
        vert = np.empty(len(pos), dtype=[("p", "<f4", 3), ("c", "u1", 3), ("q", "<f4")])
        vert["p"] = pos
        vert["c"] = linear_to_srgb_u8(data["color"][:, :3])
        vert["q"] = data["confidence"]
        blobs = [vert.tobytes()]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        for blob in blobs:
            f.write(blob)
    return len(pos)


def _image_bytes(image: bpy.types.Image | None) -> tuple[bytes, str] | None:
    """PNG/JPEG bytes of an image datablock (packed data or its file), or None."""
    if image is None:
        return None
    raw = None
    if image.packed_file is not None:
        raw = bytes(image.packed_file.data)
    elif image.filepath:
        path = bpy.path.abspath(image.filepath)
        if os.path.isfile(path):
            with open(path, "rb") as f:
                raw = f.read()
    if raw is None:
        return None
    if raw[:8] == b"\x89PNG\r\n\x1a\n":
        return raw, "image/png"
    if raw[:3] == b"\xff\xd8\xff":
        return raw, "image/jpeg"
    return None


class _Glb:
    """Accumulates buffer views/accessors for one binary glTF."""

    def __init__(self) -> None:
        self.bin = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes, target: int | None = None) -> int:
        while len(self.bin) % 4:
            self.bin.append(0)
        entry = {"buffer": 0, "byteOffset": len(self.bin), "byteLength": len(data)}
        if target is not None:
            entry["target"] = target
        self.bin.extend(data)
        self.views.append(entry)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, kind: str, component: int, target: int | None,
                 minmax: bool = False) -> int:
        acc = {"bufferView": self.view(np.ascontiguousarray(arr).tobytes(), target),
               "componentType": component, "count": int(arr.shape[0]), "type": kind}
        if minmax and len(arr):
            acc["min"] = [float(v) for v in arr.min(axis=0)]
            acc["max"] = [float(v) for v in arr.max(axis=0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(path: str, made: dict) -> dict[str, int]:
    """Binary glTF 2.0 of a reconstruction (`reconstruct_image`'s result): the textured mesh
    (unlit material), the point cloud (POINTS with COLOR_0) and the camera, camera-local."""
    _check_target(path)
    glb = _Glb()
    doc: dict = {"asset": {"version": "2.0", "generator": "UniK3D for Blender"},
                 "scene": 0, "scenes": [{"nodes": []}], "nodes": [], "meshes": []}
    counts: dict[str, int] = {}
    if made.get("mesh") is not None:
        data = mesh_data(made["mesh"])
        attrs = {"POSITION": glb.accessor(data["positions"].astype(np.float32), "VEC3", 5126, 34962, True),
                 "TEXCOORD_0": glb.accessor(np.stack([data["uv"][:, 0], 1.0 - data["uv"][:, 1]], 1)
                                            .astype(np.float32), "VEC2", 5126, 34962)}
        prim = {"attributes": attrs, "mode": 4,
                "indices": glb.accessor(data["triangles"].reshape(-1).astype(np.uint32), "SCALAR", 5125, 34963)}
        picture = _image_bytes(made.get("image"))
        if picture is not None:
            raw, mime = picture
            doc["images"] = [{"bufferView": glb.view(raw), "mimeType": mime}]
            doc["samplers"] = [{"magFilter": 9729, "minFilter": 9729, "wrapS": 33071, "wrapT": 33071}]
            doc["textures"] = [{"sampler": 0, "source": 0}]
            doc["materials"] = [{"name": "photo", "pbrMetallicRoughness": {
                "baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0},
                "extensions": {"KHR_materials_unlit": {}}}]
            doc["extensionsUsed"] = ["KHR_materials_unlit"]
            prim["material"] = 0
        doc["meshes"].append({"name": made["mesh"].name, "primitives": [prim]})
        doc["nodes"].append({"name": made["mesh"].name, "mesh": len(doc["meshes"]) - 1})
        counts["mesh_vertices"] = len(data["positions"])
        counts["mesh_triangles"] = len(data["triangles"])
    if made.get("points") is not None:
        data = point_data(made["points"])
        prim = {"mode": 0, "attributes": {
            "POSITION": glb.accessor(data["positions"].astype(np.float32), "VEC3", 5126, 34962, True),
            "COLOR_0": glb.accessor(np.clip(data["color"][:, :3], 0, 1).astype(np.float32), "VEC3", 5126, 34962)}}
        doc["meshes"].append({"name": made["points"].name, "primitives": [prim]})
        doc["nodes"].append({"name": made["points"].name, "mesh": len(doc["meshes"]) - 1})
        counts["points"] = len(data["positions"])
    cam = made.get("camera")
    if cam is not None and cam.data.type == "PERSP":
        scene = bpy.context.scene
        w, h = scene.render.resolution_x, scene.render.resolution_y
        fit = cam.data.sensor_fit
        if fit == "VERTICAL":
            yfov = cam.data.angle_y
        elif fit == "AUTO" and h > w:       # AUTO fits sensor_width to the longer side
            yfov = cam.data.angle_x
        else:
            yfov = 2 * math.atan(math.tan(cam.data.angle_x / 2) * h / w)
        doc["cameras"] = [{"type": "perspective", "perspective": {
            "yfov": float(yfov), "aspectRatio": w / h, "znear": float(cam.data.clip_start),
            "zfar": float(cam.data.clip_end)}}]
        doc["nodes"].append({"name": cam.name, "camera": 0})
    if not doc["meshes"]:
        del doc["meshes"]
    doc["scenes"][0]["nodes"] = list(range(len(doc["nodes"])))
    while len(glb.bin) % 4:
        glb.bin.append(0)
    doc["buffers"] = [{"byteLength": len(glb.bin)}]
    doc["bufferViews"], doc["accessors"] = glb.views, glb.accessors
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(glb.bin)
    with open(path, "wb") as f:
        f.write(struct.pack("<4sII", b"glTF", 2, total))
        f.write(struct.pack("<I4s", len(js), b"JSON"))
        f.write(js)
        f.write(struct.pack("<I4s", len(glb.bin), b"BIN\x00"))
        f.write(glb.bin)
    return counts
