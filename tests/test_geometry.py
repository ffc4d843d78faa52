"""Prediction → Blender objects: vertices and points where the rays say, in world space; depth
jumps cut; colours from the right pixels. Every test builds into a fresh empty file."""
from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.geometry.materials import srgb_to_linear  # noqa: E402
from unik3d_blender.geometry.mesh import set_max_stretch  # noqa: E402
from unik3d_blender.geometry.sampling import sample_indices  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402

H, W = 30, 44


class FixedFit:
    """Stands in for camera_fit (its own tests cover the fit): a plain 50 mm perspective."""
    kind = "PERSP"
    residual_deg = 0.0

    def apply(self, camera_data, scene=None):
        camera_data.type = "PERSP"
        camera_data.lens = 50.0


def fisheye_rays(h: int = H, w: int = W, fov_deg: float = 150.0, cx: float | None = None) -> np.ndarray:
    """Equidistant fisheye rays, off-centre principal point: not a pinhole, not symmetric."""
    cx = w * 0.4 if cx is None else cx
    cy = h * 0.55
    f = (w / 2) / math.radians(fov_deg / 2)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x, y = (u - cx) / f, (v - cy) / f
    theta = np.hypot(x, y)
    phi = np.arctan2(y, x)
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)


def pinhole_rays(h: int = H, w: int = W, f: float = 40.0) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    r = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    return r / np.linalg.norm(r, axis=-1, keepdims=True)


def asymmetric_image(h: int = H, w: int = W) -> np.ndarray:
    """Red grows to the right, green grows downwards, blue marks the top-left corner."""
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.round(255 * u / (w - 1))
    img[..., 1] = np.round(255 * v / (h - 1))
    img[: h // 4, : w // 4, 2] = 255
    return img


def smooth_distance(h: int = H, w: int = W) -> np.ndarray:
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    return 2.0 + 0.5 * np.sin(u / 7.0) + 0.3 * np.cos(v / 5.0) + 0.01 * u


def world_expected(pred: Prediction, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """The architecture's world frame: (x_cv, z_cv, −y_cv)."""
    p = pred.rays[rows, cols] * pred.distance[rows, cols, None]
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]], axis=1)


def to_world(obj, local: np.ndarray) -> np.ndarray:
    m = np.array(obj.matrix_world)
    return local @ m[:3, :3].T + m[:3, 3]


def mesh_arrays(mesh):
    nv = len(mesh.vertices)
    co = np.empty(nv * 3, np.float32)
    mesh.attributes["position"].data.foreach_get("vector", co)
    nc = len(mesh.loops)
    corner = np.empty(nc, np.int32)
    mesh.attributes[".corner_vert"].data.foreach_get("value", corner)
    uv = np.empty(nc * 2, np.float32)
    mesh.attributes[mesh.uv_layers[0].name].data.foreach_get("vector", uv)
    return co.reshape(-1, 3), corner.reshape(-1, 3), uv.reshape(-1, 2)


def point_arrays(cloud):
    n = len(cloud.points)
    out = {}
    for name, prop, width in (("position", "vector", 3), ("Color", "color", 4), ("radius", "value", 1),
                              ("confidence", "value", 1)):
        buf = np.empty(n * width, np.float32)
        cloud.attributes[name].data.foreach_get(prop, buf)
        out[name] = buf.reshape(n, width) if width > 1 else buf
    return out


def evaluated_mesh(obj):
    dg = bpy.context.evaluated_depsgraph_get()
    return obj.evaluated_get(dg).data


def build(pred, outputs=("mesh", "points", "camera"), **kw):
    return reconstruct.build_from_prediction(pred, "scan", outputs, fit=FixedFit(), **kw)


def test_mesh_vertices_lie_on_the_rays_in_world_space(bpy_fresh):
    pred = Prediction.from_rays(fisheye_rays(), smooth_distance(), image=asymmetric_image())
    made = build(pred, outputs=("mesh",))
    obj = made["mesh"]
    co, tris, uv = mesh_arrays(obj.data)
    assert len(co) == H * W
    # Each corner's UV names its pixel; the vertex must sit at ray × distance of that pixel.
    col = np.floor(uv[:, 0] * W).astype(int)
    row = np.floor((1.0 - uv[:, 1]) * H).astype(int)
    world = to_world(obj, co[tris.ravel()])
    np.testing.assert_allclose(world, world_expected(pred, row, col), atol=2e-5)
    # Every vertex is used and every pixel has exactly one vertex.
    assert len(np.unique(tris)) == H * W
    assert len(set(zip(row.tolist(), col.tolist()))) == H * W


def test_points_lie_on_the_rays_with_the_right_colours(bpy_fresh):
    img = asymmetric_image()
    pred = Prediction.from_rays(fisheye_rays(), smooth_distance(), image=img,
                                confidence=np.random.default_rng(0).random((H, W)))
    made = build(pred, outputs=("points",))
    obj = made["points"]
    assert obj.type == "POINTCLOUD"
    pts = point_arrays(obj.data)
    world = to_world(obj, pts["position"])
    rows, cols = np.divmod(np.arange(H * W), W)
    expected = world_expected(pred, rows, cols)
    # Match points to pixels by position (distances differ everywhere, so this is a bijection).
    got_order = np.lexsort(world.T[::-1])
    exp_order = np.lexsort(expected.T[::-1])
    np.testing.assert_allclose(world[got_order], expected[exp_order], atol=2e-5)
    pix = exp_order
    want = srgb_to_linear(img[rows[pix], cols[pix]])
    np.testing.assert_allclose(pts["Color"][got_order, :3], want, atol=1e-6)
    np.testing.assert_allclose(pts["confidence"][got_order], pred.confidence[rows[pix], cols[pix]], rtol=1e-6)


def test_mesh_texture_shows_the_pixel_of_each_vertex(bpy_fresh):
    """The packed image sampled at a vertex's UV is that vertex's pixel (orientation check)."""
    img = asymmetric_image()
    pred = Prediction.from_rays(pinhole_rays(), smooth_distance(), image=img)
    made = build(pred, outputs=("mesh",))
    image = made["image"]
    assert image.packed_file is not None and tuple(image.size) == (W, H)
    tex = [n for n in made["material"].node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert tex and tex[0].image == image
    px = np.empty(W * H * 4, np.float32)
    image.pixels.foreach_get(px)
    px = px.reshape(H, W, 4)           # bottom row first, as Blender stores it
    co, tris, uv = mesh_arrays(made["mesh"].data)
    x = np.floor(uv[:, 0] * W).astype(int)
    y = np.floor(uv[:, 1] * H).astype(int)
    sampled = np.round(px[y, x, :3] * 255).astype(int)
    # the same vertex positions tell which pixel it is, independently of the UVs
    world = to_world(made["mesh"], co[tris.ravel()])
    rows, cols = np.divmod(np.arange(H * W), W)
    exp = world_expected(pred, rows, cols)
    idx = np.argmin(((world[:, None, :] - exp[None, :, :]) ** 2).sum(-1), axis=1)
    assert np.allclose(world, exp[idx], atol=2e-5)
    np.testing.assert_array_equal(sampled, img[rows[idx], cols[idx]].astype(int))
    # top-left of the photo is blue: it must be at the top-left of the texture (high v)
    assert px[H - 1, 0, 2] == 1.0 and px[0, 0, 2] == 0.0


def test_faces_across_a_depth_jump_are_removed_and_threshold_is_adjustable(bpy_fresh):
    u, _ = np.meshgrid(np.arange(W), np.arange(H))
    dist = np.where(u < W // 2, 2.0, 3.0)
    pred = Prediction.from_rays(pinhole_rays(), dist)
    obj = build(pred, outputs=("mesh",))["mesh"]
    all_faces = 2 * (H - 1) * (W - 1)
    assert len(obj.data.polygons) == all_faces          # the cut is non-destructive
    assert obj.data.validate(verbose=False) is False
    ev = evaluated_mesh(obj)
    co, tris, _ = mesh_arrays(ev)
    d = np.linalg.norm(co, axis=1)
    near = d[tris] < 2.5
    assert len(tris) == all_faces - 2 * (H - 1)         # exactly the column of cells at the jump
    assert np.all(near.all(axis=1) | (~near).all(axis=1))
    set_max_stretch(obj, 1e5)
    assert len(evaluated_mesh(obj).polygons) == all_faces


def test_a_steep_but_continuous_surface_keeps_its_faces(bpy_fresh):
    """A floor-like plane tilted 60° from facing the camera (≈ 80° at the far edge of the view)
    is no discontinuity."""
    rays = pinhole_rays()
    n = np.array([0.0, -math.sin(math.radians(60)), -math.cos(math.radians(60))])  # plane n·X = -1
    dist = -1.0 / (rays @ n)
    assert np.all(dist > 0)
    obj = build(Prediction.from_rays(rays, dist), outputs=("mesh",))["mesh"]
    assert len(evaluated_mesh(obj).polygons) == 2 * (H - 1) * (W - 1)


def test_non_finite_points_are_dropped(bpy_fresh):
    dist = smooth_distance()
    dist[3, 5] = np.nan
    dist[10, 0] = np.inf
    dist[20, 30] = 0.0
    rays = fisheye_rays()
    rays[7, 7] = np.nan
    made = build(Prediction.from_rays(rays, dist), outputs=("mesh", "points"))
    mesh, cloud = made["mesh"].data, made["points"].data
    assert len(mesh.vertices) == H * W - 4
    assert len(cloud.points) == H * W - 4
    co, tris, _ = mesh_arrays(mesh)
    assert np.isfinite(co).all() and np.isfinite(point_arrays(cloud)["position"]).all()
    # each missing pixel takes out the (up to) 6 triangles around it
    assert len(tris) < 2 * (H - 1) * (W - 1)
    # the edges made by hand are exactly the triangles' edges: nothing for validate() to fix,
    # no loose wire at the holes
    n_edges = len(mesh.edges)
    assert mesh.validate(verbose=False) is False
    assert len(mesh.edges) == n_edges
    used = {tuple(sorted(e)) for t in tris.tolist() for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert {tuple(sorted(e.vertices)) for e in mesh.edges} == used


def test_mesh_step_samples_every_nth_pixel_and_the_border(bpy_fresh):
    pred = Prediction.from_rays(fisheye_rays(), smooth_distance(), image=asymmetric_image())
    obj = build(pred, outputs=("mesh",), mesh_step=4)["mesh"]
    rows, cols = sample_indices(H, 4), sample_indices(W, 4)
    assert rows[-1] == H - 1 and cols[-1] == W - 1
    co, tris, uv = mesh_arrays(obj.data)
    assert len(co) == len(rows) * len(cols)
    col = np.floor(uv[:, 0] * W).astype(int)
    row = np.floor((1.0 - uv[:, 1]) * H).astype(int)
    assert set(np.unique(row)) == set(rows.tolist()) and set(np.unique(col)) == set(cols.tolist())
    np.testing.assert_allclose(to_world(obj, co[tris.ravel()]), world_expected(pred, row, col), atol=2e-5)
    # distance attribute matches the pixel it belongs to
    dist = np.empty(len(co), np.float32)
    obj.data.attributes["distance"].data.foreach_get("value", dist)
    np.testing.assert_allclose(dist[tris.ravel()], pred.distance[row, col], rtol=1e-6)


def test_point_radius_is_the_pixel_footprint(bpy_fresh):
    f = 40.0
    dist = np.full((H, W), 3.0)
    cloud = build(Prediction.from_rays(pinhole_rays(f=f), dist), outputs=("points",))["points"].data
    pts = point_arrays(cloud)
    centre = np.argmin(np.linalg.norm(pts["position"][:, :2], axis=1))
    # at the image centre neighbouring rays are 1/f rad apart; the disc covers the square pixel
    assert pts["radius"][centre] == pytest.approx(3.0 / f / math.sqrt(2), rel=2e-3)
    assert np.all(pts["radius"] <= pts["radius"][centre] * 1.0001)   # pixels shrink off-axis


def test_rig_stands_upright_and_camera_looks_along_plus_y(bpy_fresh):
    pred = Prediction.from_rays(pinhole_rays(), smooth_distance(), image=asymmetric_image())
    made = build(pred)
    rig, cam = made["rig"], made["camera"]
    assert tuple(round(a, 6) for a in rig.rotation_euler) == (round(math.pi / 2, 6), 0.0, 0.0)
    for key in ("camera", "mesh", "points"):
        assert made[key].parent == rig
        np.testing.assert_allclose(np.array(made[key].matrix_local), np.eye(4), atol=1e-7)
        assert made[key].name in made["collection"].objects
    m = np.array(cam.matrix_world)
    np.testing.assert_allclose(m[:3, :3] @ [0, 0, -1], [0, 1, 0], atol=1e-7)   # view direction
    np.testing.assert_allclose(m[:3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-7)    # camera up = world Z
    scene = bpy.context.scene
    assert (scene.render.resolution_x, scene.render.resolution_y) == (W, H)
    assert cam.data.background_images[0].image == made["image"]
    assert "unik3d_hfov_deg" in cam and "unik3d_fit_residual_deg" in cam
    # the image's top row is up in the world: pixels of row 0 sit higher than those of the last row
    co, tris, uv = mesh_arrays(made["mesh"].data)
    world = to_world(made["mesh"], co)
    assert world[: W, 2].mean() > world[-W:, 2].mean()


@pytest.mark.parametrize("shown", ["mesh", "points"])
def test_render_through_the_fitted_camera_reproduces_the_photo(bpy_fresh, tmp_path, shown):
    """The whole chain (rays → fitted camera, rig, UVs or point colours, packed photo, emission
    material): a Cycles render through the built camera shows the source image, pixel for pixel."""
    from PIL import Image

    from unik3d_blender.render.preview import render_preview
    h, w = 36, 48
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    f, cx, cy = 40.0, w / 2 + 3.0, h / 2 - 2.0
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 2, : w // 3] = (255, 0, 0)
    img[h // 2:, w // 3:] = (0, 200, 255)
    img[: h // 2, 2 * w // 3:] = (255, 255, 0)
    pred = Prediction.from_rays(rays, 3.0 + 0.02 * u, image=img)
    made = reconstruct.build_from_prediction(pred, "photo", (shown, "camera"))
    assert made["camera"]["unik3d_fit_residual_deg"] < 0.05
    bpy.context.scene.cycles.filter_width = 0.01       # sample pixel centres only
    out = render_preview(str(tmp_path / "p.png"), camera=made["camera"], max_size=w, samples=8)
    got = np.asarray(Image.open(out).convert("RGB")).astype(int)
    assert got.shape == img.shape
    diff = np.abs(got - img.astype(int)).max(axis=-1)
    # Colour edges are blurred by texture filtering and the pixel filter, and vertices sit at
    # pixel centres (the outer half-pixel ring shows the background): skip those pixels.
    pad = np.pad(img.astype(int), ((1, 1), (1, 1), (0, 0)), mode="edge")
    edge = np.zeros((h, w), bool)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            edge |= np.any(pad[dy:dy + h, dx:dx + w] != img, axis=-1)
    edge[[0, -1], :] = edge[:, [0, -1]] = True
    assert np.mean(~edge) > 0.6
    bad = np.argwhere(diff * ~edge > 3)
    assert np.max(diff[~edge]) <= 3, [(tuple(p), got[tuple(p)].tolist(), img[tuple(p)].tolist()) for p in bad[:5]]


def test_exports_hold_the_cut_mesh_in_the_documented_frames(bpy_fresh, tmp_path):
    import json
    import struct

    from unik3d_blender.geometry import export
    u, _ = np.meshgrid(np.arange(W), np.arange(H))
    pred = Prediction.from_rays(pinhole_rays(), np.where(u < W // 2, 2.0, 3.0), image=asymmetric_image())
    made = build(pred, outputs=("mesh", "camera"))
    ev = evaluated_mesh(made["mesh"])
    n_faces = len(ev.polygons)
    assert n_faces == 2 * (H - 1) * (W - 1) - 2 * (H - 1)
    # PLY: the mesh after the cut, world frame
    export.write_ply(str(tmp_path / "m.ply"), made["mesh"])
    raw = (tmp_path / "m.ply").read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode()
    nv = int(header.split("element vertex ")[1].split()[0])
    assert f"element face {n_faces}" in header
    verts = np.frombuffer(raw[end:end + nv * 20], dtype=[("p", "<f4", 3), ("uv", "<f4", 2)])
    faces = np.frombuffer(raw[end + nv * 20:], dtype=[("n", "u1"), ("v", "<i4", 3)])
    assert len(faces) == n_faces and np.all(faces["n"] == 3)
    col = np.floor(verts["uv"][:, 0] * W).astype(int)
    row = np.floor((1 - verts["uv"][:, 1]) * H).astype(int)
    np.testing.assert_allclose(verts["p"], world_expected(pred, row, col), atol=2e-5)
    # glTF: camera-local = OpenCV (x, −y, −z), UVs with v down, the photo embedded
    export.write_glb(str(tmp_path / "m.glb"), made)
    glb = (tmp_path / "m.glb").read_bytes()
    jlen = struct.unpack("<I", glb[12:16])[0]
    doc = json.loads(glb[20:20 + jlen])
    binary = glb[20 + jlen + 8:]
    prim = doc["meshes"][0]["primitives"][0]

    def accessor(i, dtype, width):
        acc = doc["accessors"][i]
        view = doc["bufferViews"][acc["bufferView"]]
        arr = np.frombuffer(binary[view["byteOffset"]:view["byteOffset"] + view["byteLength"]], dtype)
        return arr.reshape(acc["count"], width) if width > 1 else arr

    pos = accessor(prim["attributes"]["POSITION"], "<f4", 3)
    uv = accessor(prim["attributes"]["TEXCOORD_0"], "<f4", 2)
    idx = accessor(prim["indices"], "<u4", 1)
    assert len(idx) == 3 * n_faces
    col = np.floor(uv[:, 0] * W).astype(int)
    row = np.floor(uv[:, 1] * H).astype(int)
    cv = pred.rays[row, col] * pred.distance[row, col, None]
    np.testing.assert_allclose(pos, cv * [1, -1, -1], atol=2e-5)
    assert doc["images"][0]["mimeType"] == "image/png" and "cameras" in doc
