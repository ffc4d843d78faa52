"""Grid mesh over the prediction's pixels.

One vertex per sampled pixel (every `step` pixels, always including the last row and column),
two triangles per grid cell, nothing for pixels whose point is not finite. Triangles that span a
depth discontinuity are not deleted from the data: each face stores a `stretch` value and a
Geometry Nodes modifier deletes faces above its "Max Stretch" input, so the cut can be tuned
after the fact without rebuilding.

stretch of an edge p–q = |P_p − P_q| / (min(ρ_p, ρ_q) · |r_p − r_q|): its length compared with
that of a surface facing the camera at the nearer distance (≈ 1 there, 1/cos θ for a surface
tilted by θ, ≫ 1 across a jump); a face's stretch is the largest of its three edges.

Everything is built from contiguous numpy arrays with attribute `foreach_set`; no per-vertex
Python. Geometry is camera-local (Blender camera: −Z forward, +Y up): OpenCV (x, y, z) → (x, −y, −z).
"""
from __future__ import annotations

import bpy
import numpy as np

from ..prediction import PixelSource
from .sampling import CV_TO_LOCAL, sample_indices

DEFAULT_MAX_STRETCH = 10.0
# Default density: the finest step under this many vertices. A grid vertex costs ~70 bytes of
# .blend (position, two triangles' corners, edges, UVs, attributes), so a 12 MP photo at step 5
# (~0.48 M vertices) keeps its .blend near 50 MB with the cloud and the exact rig.
MAX_AUTO_VERTICES = 600_000


def auto_step(height: int, width: int, max_vertices: int = MAX_AUTO_VERTICES) -> int:
    """Smallest pixel step that keeps the grid under `max_vertices` (1 up to ~0.6 MP); the point
    cloud uses it with its own limit."""
    step = 1
    while ((height - 1) // step + 2) * ((width - 1) // step + 2) > max_vertices:
        step += 1
    return step


def subsample(arr: np.ndarray, rows: np.ndarray, cols: np.ndarray, step: int) -> np.ndarray:
    if step == 1:
        return arr
    return arr[rows[:, None], cols[None, :]]


def _sq(d: np.ndarray) -> np.ndarray:
    return np.einsum("...i,...i->...", d, d)


def _edge_stretch2(p: np.ndarray, q: np.ndarray, dp: np.ndarray, dq: np.ndarray,
                   rp: np.ndarray, rq: np.ndarray) -> np.ndarray:
    """Squared stretch of edges p–q (squares spare two square roots per edge)."""
    near = np.minimum(dp, dq)
    expected2 = _sq(rp - rq)
    expected2 *= near * near
    np.maximum(expected2, np.float32(1e-24), out=expected2)
    out = _sq(p - q)
    out /= expected2
    return out


def _columns(parts: list[np.ndarray], ok: np.ndarray | None, n: int, dtype=np.int32) -> np.ndarray:
    """(n, len(parts)) array whose column k holds parts[k] (a grid) at the `ok` cells, or at every
    cell when ok is None; written in place, without stack/concatenate temporaries."""
    out = np.empty((n, len(parts)), dtype)
    if ok is None:
        view = out.reshape(*parts[0].shape, len(parts))
        for k, part in enumerate(parts):
            view[..., k] = part
    else:
        for k, part in enumerate(parts):
            out[:, k] = part[ok]
    return out


def finite_mask(P: np.ndarray, R: np.ndarray | None, D: np.ndarray) -> np.ndarray:
    """Pixels whose point, ray and distance are finite, with distance > 0. (A sum of the three
    components is finite exactly when all are, and much cheaper than isfinite(...).all(-1).)"""
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.isfinite(P[..., 0] + P[..., 1] + P[..., 2]) & np.isfinite(D) & (D > 0)
        if R is not None:
            ok &= np.isfinite(R[..., 0] + R[..., 1] + R[..., 2])
    return ok


def _ids(used: np.ndarray, start: int) -> tuple[np.ndarray, int]:
    """Consecutive ids (from `start`) for the True entries of `used`, −1 elsewhere."""
    ids = np.full(used.shape, -1, np.int32)
    n = int(used.sum())
    ids[used] = np.arange(start, start + n, dtype=np.int32)
    return ids, start + n


# What `grid_geometry` reads at the grid's pixels.
GRID_KEYS = ("points", "rays", "distance", "confidence")


def grid_pixels(height: int, width: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """The rows and columns of the mesh's vertices."""
    return sample_indices(height, step), sample_indices(width, step)


def grid_geometry(pred: PixelSource, step: int = 1, topology: bool = True) -> dict[str, np.ndarray]:
    """The mesh as arrays: vertices (camera-local), triangles, the edges those triangles use and
    each corner's edge, per-vertex pixel (row, col), distance, confidence, per-face stretch.
    Pure numpy (also used by exports and tests).

    `full_grid` says whether every grid vertex is valid (the usual case), when the topology is
    that of `full_grid_topology`. With `topology=False` a full grid's topology arrays are left
    out (a mesh prebuilt with `topology_mesh` already has them); other grids always get theirs."""
    rows, cols = grid_pixels(pred.height, pred.width, step)
    P, R, D, C = (pred.values(key, rows, cols) for key in GRID_KEYS)
    gh, gw = len(rows), len(cols)
    valid = finite_mask(P, R, D)
    all_valid = bool(valid.all())
    if all_valid:
        index = np.arange(gh * gw, dtype=np.int32).reshape(gh, gw)
    else:
        index, _ = _ids(valid, 0)
    if all_valid:
        vertices = P.reshape(-1, 3) * CV_TO_LOCAL
        pix_rows = np.repeat(rows.astype(np.int32), gw)
        pix_cols = np.tile(cols.astype(np.int32), gh)
        distance = D.reshape(-1)
        confidence = C.reshape(-1)
    else:
        vertices = P[valid] * CV_TO_LOCAL
        pix_rows = np.broadcast_to(rows[:, None], (gh, gw))[valid].astype(np.int32)
        pix_cols = np.broadcast_to(cols[None, :], (gh, gw))[valid].astype(np.int32)
        distance = D[valid]
        confidence = C[valid]

    out = {"rows": pix_rows, "cols": pix_cols, "full_grid": all_valid,
           "vertices": np.ascontiguousarray(vertices, np.float32),
           "distance": np.ascontiguousarray(distance, np.float32),
           "confidence": np.ascontiguousarray(confidence, np.float32)}
    if gh < 2 or gw < 2:
        out.update(triangles=np.zeros((0, 3), np.int32), stretch=np.zeros(0, np.float32),
                   edges=np.zeros((0, 2), np.int32), corner_edges=np.zeros((0, 3), np.int32))
        return out

    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        sh = _edge_stretch2(P[:, :-1], P[:, 1:], D[:, :-1], D[:, 1:], R[:, :-1], R[:, 1:])
        sv = _edge_stretch2(P[:-1], P[1:], D[:-1], D[1:], R[:-1], R[1:])
        sg = _edge_stretch2(P[:-1, 1:], P[1:, :-1], D[:-1, 1:], D[1:, :-1], R[:-1, 1:], R[1:, :-1])
        upper_s = np.maximum(np.maximum(sv[:, :-1], sg), sh[:-1, :])
        lower_s = np.maximum(np.maximum(sg, sh[1:, :]), sv[:, 1:])
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    if all_valid:
        upper_ok = lower_ok = None
        n_up = n_lo = a.size
    else:
        upper_ok = (a >= 0) & (b >= 0) & (c >= 0)
        lower_ok = (b >= 0) & (c >= 0) & (d >= 0)
        n_up, n_lo = int(upper_ok.sum()), int(lower_ok.sum())

    def pick(x: np.ndarray, ok: np.ndarray | None) -> np.ndarray:
        return x.reshape(-1) if ok is None else x[ok]

    nf = n_up + n_lo
    stretch = np.empty(nf, np.float32)
    stretch[:n_up] = pick(upper_s, upper_ok)
    stretch[n_up:] = pick(lower_s, lower_ok)
    with np.errstate(invalid="ignore"):
        np.sqrt(stretch, out=stretch)
    stretch[~np.isfinite(stretch)] = np.float32(1e30)
    out["stretch"] = stretch
    if all_valid:
        if topology:
            out.update(full_grid_topology(gh, gw))
        return out
    out.update(_masked_topology(index, upper_ok, lower_ok, n_up, n_lo))
    return out


def full_grid_topology(gh: int, gw: int) -> dict[str, np.ndarray]:
    """Triangles, edges and corner edges of a gh × gw vertex grid with every vertex kept: what
    `grid_geometry` gives a fully valid prediction, known before the prediction is."""
    index = np.arange(gh * gw, dtype=np.int32).reshape(gh, gw)
    n = (gh - 1) * (gw - 1)
    return _masked_topology(index, None, None, n, n)


def _masked_topology(index: np.ndarray, upper_ok: np.ndarray | None, lower_ok: np.ndarray | None,
                     n_up: int, n_lo: int) -> dict[str, np.ndarray]:
    """Cell (i, j) has corners a=(i,j), b=(i,j+1), c=(i+1,j), d=(i+1,j+1) and triangles (a, c, b)
    and (b, c, d): counter-clockwise seen from the camera, so normals face it. Upper triangles
    come first, then lower ones, each row by row (the order of the `stretch` values)."""
    gh, gw = index.shape
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    nf = n_up + n_lo
    tris = np.empty((nf, 3), np.int32)
    tris[:n_up] = _columns([a, c, b], upper_ok, n_up)
    tris[n_up:] = _columns([b, c, d], lower_ok, n_lo)
    # Edges used by the kept triangles (so that no loose wire is left at holes), numbered
    # horizontal, then vertical, then diagonal; corner k's edge runs to corner k+1.
    if upper_ok is None:
        used_h = used_v = used_g = None
        eh = np.arange(gh * (gw - 1), dtype=np.int32).reshape(gh, gw - 1)
        ev = np.arange((gh - 1) * gw, dtype=np.int32).reshape(gh - 1, gw) + eh.size
        eg = np.arange((gh - 1) * (gw - 1), dtype=np.int32).reshape(gh - 1, gw - 1) + eh.size + ev.size
        counts = (eh.size, ev.size, eg.size)
    else:
        used_h = np.zeros((gh, gw - 1), bool)
        used_h[:-1] |= upper_ok
        used_h[1:] |= lower_ok
        used_v = np.zeros((gh - 1, gw), bool)
        used_v[:, :-1] |= upper_ok
        used_v[:, 1:] |= lower_ok
        used_g = upper_ok | lower_ok
        eh, n1 = _ids(used_h, 0)
        ev, n2 = _ids(used_v, n1)
        eg, n3 = _ids(used_g, n2)
        counts = (n1, n2 - n1, n3 - n2)
    edges = np.empty((sum(counts), 2), np.int32)
    o1, o2 = counts[0], counts[0] + counts[1]
    edges[:o1] = _columns([index[:, :-1], index[:, 1:]], used_h, counts[0])
    edges[o1:o2] = _columns([index[:-1, :], index[1:, :]], used_v, counts[1])
    edges[o2:] = _columns([index[:-1, 1:], index[1:, :-1]], used_g, counts[2])
    corner_edges = np.empty((nf, 3), np.int32)
    corner_edges[:n_up] = _columns([ev[:, :-1], eg, eh[:-1]], upper_ok, n_up)
    corner_edges[n_up:] = _columns([eg, eh[1:], ev[:, 1:]], lower_ok, n_lo)
    return {"triangles": tris, "edges": edges, "corner_edges": corner_edges}


def set_attribute(data, name: str, data_type: str, domain: str, values: np.ndarray,
                  prop: str = "value") -> None:
    """Write a (new or existing) attribute of a mesh or point cloud in one foreach_set."""
    attr = data.attributes.get(name) or data.attributes.new(name, data_type, domain)
    attr.data.foreach_set(prop, np.ascontiguousarray(values).ravel())


def new_mesh(name: str, geo: dict[str, np.ndarray], width: int, height: int) -> bpy.types.Mesh:
    """A Mesh datablock from `grid_geometry` arrays, with UVs and attributes."""
    mesh = _mesh_with_topology(name, len(geo["vertices"]), geo, geo["rows"], geo["cols"], width, height)
    fill_mesh(mesh, geo)
    return mesh


def topology_mesh(name: str, height: int, width: int, step: int) -> bpy.types.Mesh:
    """The mesh of a fully valid `height` × `width` prediction at `step`, before the prediction
    exists: faces, edges and UVs, every vertex at the origin. `fill_mesh` completes it."""
    rows, cols = sample_indices(height, step), sample_indices(width, step)
    gh, gw = len(rows), len(cols)
    topo = full_grid_topology(gh, gw) if gh > 1 and gw > 1 else {"triangles": np.zeros((0, 3), np.int32)}
    pix_rows = np.repeat(rows.astype(np.int32), gw)
    pix_cols = np.tile(cols.astype(np.int32), gh)
    return _mesh_with_topology(name, gh * gw, topo, pix_rows, pix_cols, width, height)


def fill_mesh(mesh: bpy.types.Mesh, geo: dict[str, np.ndarray]) -> None:
    """Positions and the per-vertex / per-face values of `geo` into a mesh of the same topology."""
    set_attribute(mesh, "position", "FLOAT_VECTOR", "POINT", geo["vertices"], "vector")
    set_attribute(mesh, "distance", "FLOAT", "POINT", geo["distance"])
    set_attribute(mesh, "confidence", "FLOAT", "POINT", geo["confidence"])
    set_attribute(mesh, "stretch", "FLOAT", "FACE", geo["stretch"])
    mesh.update()


def _mesh_with_topology(name: str, nv: int, topo: dict[str, np.ndarray], rows: np.ndarray,
                        cols: np.ndarray, width: int, height: int) -> bpy.types.Mesh:
    mesh = bpy.data.meshes.new(name)
    nf = len(topo["triangles"])
    mesh.vertices.add(nv)
    if nf:
        mesh.loops.add(3 * nf)
        mesh.polygons.add(nf)
        mesh.edges.add(len(topo["edges"]))
        set_attribute(mesh, ".edge_verts", "INT32_2D", "EDGE", topo["edges"])
        set_attribute(mesh, ".corner_vert", "INT", "CORNER", topo["triangles"])
        set_attribute(mesh, ".corner_edge", "INT", "CORNER", topo["corner_edges"])
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
    # Edges are given, so no edge calculation (the slowest part of building a big mesh).
    # UVs: pixel centres, v up (Blender images start at the bottom row). A FLOAT2 corner
    # attribute is a UV map.
    u = (cols.astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / width)
    v = np.float32(1.0) - (rows.astype(np.float32) + np.float32(0.5)) * np.float32(1.0 / height)
    uv_vert = np.stack([u, v], axis=1)
    if nf:
        # Gather each (u, v) pair as one 8-byte item: several times faster than take(axis=0).
        pairs = np.ascontiguousarray(uv_vert, np.float32).view(np.int64).reshape(-1)
        corner_uv = pairs[topo["triangles"].reshape(-1)].view(np.float32)
        set_attribute(mesh, "UVMap", "FLOAT2", "CORNER", corner_uv, "vector")
    else:
        mesh.attributes.new("UVMap", "FLOAT2", "CORNER")
    return mesh


def cleanup_node_group(name: str, max_stretch: float = DEFAULT_MAX_STRETCH) -> bpy.types.NodeTree:
    """Geometry Nodes: delete faces whose stored `stretch` exceeds the "Max Stretch" input."""
    tree = bpy.data.node_groups.new(name, "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    sock = tree.interface.new_socket("Max Stretch", in_out="INPUT", socket_type="NodeSocketFloat")
    sock.default_value = max_stretch
    sock.min_value = 1.0
    sock.max_value = 1e6
    sock.description = ("Faces whose longest edge is more than this many times longer than a "
                        "camera-facing surface's would be are removed (depth discontinuities)")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    gin = nodes.new("NodeGroupInput")
    gout = nodes.new("NodeGroupOutput")
    attr = nodes.new("GeometryNodeInputNamedAttribute")
    attr.data_type = "FLOAT"
    attr.inputs["Name"].default_value = "stretch"
    cmp = nodes.new("FunctionNodeCompare")
    cmp.data_type = "FLOAT"
    cmp.operation = "GREATER_THAN"
    delete = nodes.new("GeometryNodeDeleteGeometry")
    delete.domain = "FACE"
    delete.mode = "ALL"
    gin.location, attr.location, cmp.location = (-500, 0), (-500, -200), (-250, -150)
    delete.location, gout.location = (0, 0), (250, 0)
    links.new(attr.outputs["Attribute"], cmp.inputs[0])
    links.new(gin.outputs[1], cmp.inputs[1])
    links.new(gin.outputs[0], delete.inputs["Geometry"])
    links.new(cmp.outputs["Result"], delete.inputs["Selection"])
    links.new(delete.outputs["Geometry"], gout.inputs[0])
    return tree


def set_max_stretch(obj: bpy.types.Object, value: float) -> None:
    """Change the discontinuity threshold of a mesh made here."""
    mod = obj.modifiers.get("UniK3D Cleanup")
    if mod is None or mod.node_group is None:
        raise ValueError(f"{obj.name} has no UniK3D Cleanup modifier")
    ident = next(s.identifier for s in mod.node_group.interface.items_tree
                 if getattr(s, "in_out", "") == "INPUT" and s.name == "Max Stretch")
    mod[ident] = float(value)
    obj.update_tag()


def build_mesh_object(pred: PixelSource, name: str, *, step: int | None = None,
                      max_stretch: float = DEFAULT_MAX_STRETCH,
                      material: bpy.types.Material | None = None,
                      created: list | None = None,
                      geo: dict[str, np.ndarray] | None = None,
                      prebuilt: bpy.types.Mesh | None = None) -> bpy.types.Object:
    """The mesh object (not linked to any collection). Datablocks made are appended to `created`.
    `geo`: `grid_geometry(pred, step)` when already computed (e.g. in a worker thread).
    `prebuilt`: a `topology_mesh` of this grid, used when the prediction fills the whole grid
    (the caller removes it otherwise)."""
    created = created if created is not None else []
    step = int(step) if step else auto_step(pred.height, pred.width)
    if geo is None:
        geo = grid_geometry(pred, step, topology=prebuilt is None)
    if prebuilt is not None and geo["full_grid"]:
        mesh = prebuilt
        mesh.name = name
        fill_mesh(mesh, geo)
    else:
        if "triangles" not in geo:   # a full grid computed for a prebuild that did not fit
            gh, gw = len(sample_indices(pred.height, step)), len(sample_indices(pred.width, step))
            geo = {**geo, **full_grid_topology(gh, gw)}
        mesh = new_mesh(name, geo, pred.width, pred.height)
        created.append(mesh)
    if material is not None:
        mesh.materials.append(material)
    obj = bpy.data.objects.new(name, mesh)
    created.append(obj)
    tree = cleanup_node_group(f"{name} Cleanup", max_stretch)
    created.append(tree)
    mod = obj.modifiers.new("UniK3D Cleanup", "NODES")
    mod.node_group = tree
    set_max_stretch(obj, max_stretch)
    obj["unik3d_mesh_step"] = step
    return obj
