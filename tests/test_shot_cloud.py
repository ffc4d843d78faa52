"""One cloud for the shot: every N-th frame fused in world space along a tracked camera.

The shot is the analytic set (synth/moving_set.py) seen along a keyed camera, with exact predictions:
the fused cloud must lie on the set (accuracy), cover what the fused frames saw (completeness),
carry the set's colours, drop a box that moves through the set (agreement filter), and weigh
colours by confidence (larger = less reliable). The optional mesh of the fused surface must lie on
the set too, cover it, face the cameras that saw it, and leave the moving box out.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")
cKDTree = pytest.importorskip("scipy.spatial").cKDTree

from synth.moving_set import Truth, colour, surface_distance, truth_runner  # noqa: E402
from tests.test_shot_along import START, keyed_camera  # noqa: E402
from synth.tracked_shot import make_clip  # noqa: E402
from tests.test_video_blender import _scene_counts, add_movie  # noqa: E402
from unik3d_blender import compat  # noqa: E402
from unik3d_blender import video as uvideo  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.video import fuse, shot_cloud  # noqa: E402

VOXEL = 0.05
MOVER = ((-1.3, 2.2, -1.5), (-1.0, 2.5, 0.3), (0.35, 0.0, 0.0))  # jumps 0.35 m a frame


def _shot(tmp_path, truth: Truth):
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    strip = add_movie(scene, movie, frame_start=START)
    keyed_camera(scene, truth)
    summary = uvideo.reconstruct_strip(strip, scene, runner=truth_runner(truth),
                                       cache_dir=str(tmp_path / "c"), along_camera="Tracked")
    return scene, summary


def _cloud_positions(obj) -> np.ndarray:
    dg = bpy.context.evaluated_depsgraph_get()
    geom = obj.evaluated_get(dg).evaluated_geometry()
    pc = geom.pointcloud
    pos = np.zeros(len(pc.points) * 3, np.float32)
    pc.attributes["position"].data.foreach_get("vector", pos)
    return pos.reshape(-1, 3)


def test_fused_cloud_lies_on_the_set_and_covers_it(bpy_fresh, tmp_path):
    truth = Truth(n=8)
    scene, summary = _shot(tmp_path, truth)
    ply = tmp_path / "shot.ply"
    before = scene.frame_current
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=2, voxel=VOXEL, ply_path=ply)
    assert scene.frame_current == before and out["frames"] == 4
    obj = out["object"]
    assert obj.type == ("POINTCLOUD" if compat.HAS_POINTCLOUD_CONVERT else "MESH")
    assert obj.name in summary["objects"]["collection"].objects
    pos = _cloud_positions(obj)
    assert len(pos) == out["points"] and out["points"] > 1000
    # Accuracy: each point is a voxel's mean of points on the set (flat within a voxel except
    # at edges and corners).
    acc = surface_distance(pos)
    assert np.median(acc) < 1e-3 and np.percentile(acc, 99) < VOXEL
    # Completeness: what the fused frames saw is covered within one voxel.
    seen = np.concatenate([truth.world_points(v) for v in (1, 3, 5, 7)])
    near, _ = cKDTree(pos).query(seen)
    assert np.mean(near < VOXEL) > 0.98
    # Colours are the set's (away from the checker's edges).
    fused = out["fused"]
    inner = np.all(np.abs(np.asarray(fused.positions[out["kept"]]) * 2.0 % 1.0 - 0.5) < 0.4, 1)
    want = colour(fused.positions[out["kept"]][inner])
    assert np.mean(np.all(fused.srgb[out["kept"]][inner] == want, 1)) > 0.97
    # The PLY has every point.
    header = ply.read_bytes()[:400].split(b"end_header")[0].decode()
    assert f"element vertex {out['points']}" in header


def test_agreement_filter_drops_a_moving_box(bpy_fresh, tmp_path):
    truth = Truth(n=8, mover=MOVER)
    scene, summary = _shot(tmp_path, truth)
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=VOXEL)
    fused = out["fused"]
    off_set = surface_distance(fused.positions) > 2 * VOXEL  # on the mover, not the static set
    assert off_set.sum() > 500  # the mover left plenty of voxels behind it...
    # ...and they are dropped, but for the few no other frame looked at (nothing contradicts them).
    assert np.mean(out["kept"][off_set]) < 0.02
    # The static set stays: nearly every voxel on it is kept.
    assert np.mean(out["kept"][~off_set]) > 0.9


def _mesh_world(obj) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) world, quads (F, 4)) of a mesh object."""
    data = obj.data
    co = np.zeros(len(data.vertices) * 3)
    data.vertices.foreach_get("co", co)
    m = np.array(obj.matrix_world)
    verts = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    loops = np.zeros(len(data.loops), np.int64)
    data.loops.foreach_get("vertex_index", loops)
    assert all(len(p.vertices) == 4 for p in data.polygons)
    return verts, loops.reshape(-1, 4)


def _near_an_edge(points: np.ndarray, r: float) -> np.ndarray:
    """Points within r of two faces of the set (the room's and the boxes'): near an edge or a
    corner, where a cell of the mesh spans both faces."""
    from synth.moving_set import BOXES, ROOM
    near = np.zeros(len(points), np.int64)
    for lo, hi in (ROOM, *BOXES):
        within = (points > lo - r) & (points < hi + r)
        for axis in range(3):
            others = np.delete(within, axis, axis=1).all(axis=1)
            for plane in (lo[axis], hi[axis]):
                near += others & (np.abs(points[:, axis] - plane) < r)
    return near >= 2


def test_fused_mesh_lies_on_the_set_covers_it_and_faces_the_cameras(bpy_fresh, tmp_path):
    truth = Truth(n=8)
    scene, summary = _shot(tmp_path, truth)
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=VOXEL, mesh=True)
    obj = out["mesh"]
    assert obj.type == "MESH" and obj.name in summary["objects"]["collection"].objects
    assert obj.data.materials[0] is not None
    size = out["mesh_voxel"]  # from the rays' spacing: 64×48 rays over the room
    verts, quads = _mesh_world(obj)
    assert len(quads) > 500
    # On the set: surface nets put each vertex on the zero level of the fused distance field,
    # within a fraction of a voxel except where the set's boxes have edges and corners.
    acc = surface_distance(verts)
    assert np.median(acc) < 0.05 * size and np.percentile(acc, 95) < 0.5 * size
    # Covers what the frames saw.
    seen = np.concatenate([truth.world_points(v) for v in range(1, truth.n + 1, 2)])
    near, _ = cKDTree(verts).query(seen)
    assert np.mean(near < size) > 0.97
    # Every face faces the free side: towards a camera of the path that could see it.
    q = verts[quads]
    normal = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    centres = np.array([truth.camera_matrix(v)[:3, 3] for v in range(1, truth.n + 1)])
    facing = np.einsum("fk,cfk->cf", normal, centres[:, None] - q.mean(1)[None]) > 0
    assert np.mean(facing.any(axis=0)) > 0.99
    # The set's colours, more than two voxels away from the checker's edges (a finer mesh voxel:
    # the checker's cells are 0.5 m, the default voxel here a third of that).
    fine = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=VOXEL, mesh=True,
                                mesh_voxel=VOXEL)["mesh"]
    verts, _ = _mesh_world(fine)
    col = np.zeros(len(verts) * 4, np.float32)
    fine.data.attributes["Color"].data.foreach_get("color", col)
    inner = np.all(np.abs(verts * 2.0 % 1.0 - 0.5) < 0.5 - 2.0 * 2.5 * VOXEL, 1)
    inner &= ~_near_an_edge(verts, 2.0 * VOXEL)  # where a cell spans two faces of a box
    assert inner.sum() > 50
    from unik3d_blender.geometry.materials import linear_to_srgb_u8
    got = linear_to_srgb_u8(col.reshape(-1, 4)[inner, :3])
    assert np.mean(np.all(np.abs(got.astype(int) - colour(verts[inner])) <= 2, 1)) > 0.95


def test_fused_mesh_leaves_a_moving_box_out(bpy_fresh, tmp_path):
    truth = Truth(n=8, mover=MOVER)
    scene, summary = _shot(tmp_path, truth)
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=VOXEL, mesh=True)
    verts, _ = _mesh_world(out["mesh"])
    assert len(verts) > 500
    assert np.mean(surface_distance(verts) > 2 * out["mesh_voxel"]) < 0.01


def test_fused_mesh_voxel_defaults_to_the_spacing_of_the_rays(bpy_fresh, tmp_path):
    truth = Truth(n=4)
    scene, summary = _shot(tmp_path, truth)
    out = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=0.001, mesh=True)
    # The grid is the whole 64×48 picture: neighbouring points of frame 1 along its rows.
    p = truth.prediction(1)["points"].astype(np.float64)
    spacing = np.median(np.linalg.norm(p[:, 1:] - p[:, :-1], axis=2))
    assert out["mesh_voxel"] == pytest.approx(shot_cloud.MESH_FOOTPRINTS * spacing, rel=0.05)
    # Never finer than the cloud's voxel.
    out2 = shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=0.5, mesh=True)
    assert out2["mesh_voxel"] == 0.5


def test_a_mesh_too_fine_for_the_set_is_refused_with_nothing_made(bpy_fresh, tmp_path, monkeypatch):
    from unik3d_blender.video import fuse_mesh
    truth = Truth(n=3)
    scene, summary = _shot(tmp_path, truth)
    monkeypatch.setattr(fuse_mesh, "MAX_VOXELS", 1000)  # stands for a set far larger than memory
    before = _scene_counts()
    with pytest.raises(AddonError, match="more than 1,000 voxels of 0.05 m after 1 frames; use a larger"):
        shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=VOXEL, mesh=True, mesh_voxel=VOXEL)
    assert _scene_counts() == before


def test_colour_is_weighted_by_confidence():
    f = fuse.VoxelFusion(0.1)
    pts = np.array([[0.05, 0.05, 0.05], [1.05, 0.05, 0.05]])
    f.add(pts, np.uint8([[200, 0, 0], [200, 0, 0]]), np.array([0.1, 1.0]))
    f.add(pts, np.uint8([[0, 0, 200], [0, 0, 200]]), np.array([1.0, 0.1]))
    got = f.result().srgb
    # Weights 1/confidence: 10 : 1 towards the more reliable frame.
    np.testing.assert_array_equal(got[0], np.rint([2000 / 11, 0, 200 / 11]))
    np.testing.assert_array_equal(got[1], np.rint([200 / 11, 0, 2000 / 11]))


@pytest.mark.parametrize("case,needle", [("every", "must be 1 or more"),
                                         ("voxel", "must be more than 0 m"),
                                         ("ply", "does not exist"),
                                         ("mesh_voxel", "mesh voxel size 0.0 must be more than 0 m"),
                                         ("objects", "objects are not in this file")])
def test_fuse_refuses_bad_input_with_nothing_made(bpy_fresh, tmp_path, case, needle):
    truth = Truth(n=3)
    scene, summary = _shot(tmp_path, truth)
    kwargs = {"every": {"every": 0}, "voxel": {"voxel": 0.0},
              "ply": {"ply_path": tmp_path / "no" / "x.ply"}, "objects": {},
              "mesh_voxel": {"mesh": True, "mesh_voxel": 0.0}}[case]
    if case == "objects":
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
    before = _scene_counts()
    with pytest.raises(AddonError) as err:
        shot_cloud.fuse_shot(summary["meta"], scene, **kwargs)
    assert needle in str(err.value) and "\n" not in str(err.value)
    assert _scene_counts() == before


def test_operator_fuses_the_active_shot(bpy_fresh, tmp_path):
    from unik3d_blender.ui import strip_ops as ui
    truth = Truth(n=4)
    scene, summary = _shot(tmp_path, truth)
    ui.register()
    try:
        assert bpy.ops.unik3d.fuse_shot.poll()
        assert bpy.ops.unik3d.fuse_shot(every=2, voxel=VOXEL,
                                        ply_path=str(tmp_path / "op.ply")) == {"FINISHED"}
        fused = [o for o in summary["objects"]["collection"].objects if o.get("unik3d_fused_voxel")]
        assert len(fused) == 1 and fused[0]["unik3d_fused_frames"] == 2
        assert (tmp_path / "op.ply").stat().st_size > 1000
        assert bpy.ops.unik3d.fuse_shot(every=1, voxel=VOXEL, use_mesh=True) == {"FINISHED"}
        meshes = [o for o in summary["objects"]["collection"].objects
                  if o.get("unik3d_fused_voxel") and o.type == "MESH" and len(o.data.polygons)]
        assert len(meshes) == 1 and meshes[0]["unik3d_fused_frames"] == 4
        with pytest.raises(RuntimeError, match="not a UniK3D shot"):
            bpy.ops.unik3d.fuse_shot(shot="Nope")
    finally:
        ui.unregister()


_BLENDER42_FUSE = r'''
import json, os, sys
sys.path.insert(0, sys.argv[1])
import numpy as np, bpy
from mathutils import Matrix
from synth.moving_set import Truth, surface_distance, truth_runner
from unik3d_blender import video as uv
from unik3d_blender.video import shot_cloud
tmp = sys.argv[2]
os.makedirs(tmp + "/seq", exist_ok=True)
truth = Truth(n=3)
for k in range(1, 4):  # this venv has no PIL or PyAV: Blender writes the plate
    im = bpy.data.images.new(f"i{k}", 64, 48)
    im.pixels.foreach_set(np.full(64 * 48 * 4, 0.5, np.float32))
    im.filepath_raw = f"{tmp}/seq/p_{k:04d}.png"
    im.file_format = "PNG"; im.save()
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
strip = scene.sequence_editor_create().sequences.new_image("seq", f"{tmp}/seq/p_0001.png", 1, frame_start=1)
for k in (2, 3):
    strip.elements.append(f"p_{k:04d}.png")
cam = bpy.data.objects.new("Tracked", bpy.data.cameras.new("Tracked"))
scene.collection.objects.link(cam)
for v in (1, 2, 3):
    cam.matrix_world = Matrix(truth.camera_matrix(v).tolist())
    cam.keyframe_insert("location", frame=v); cam.keyframe_insert("rotation_euler", frame=v)
res = uv.reconstruct_strip(strip, scene, runner=truth_runner(truth), cache_dir=tmp + "/c",
                           along_camera="Tracked")
out = shot_cloud.fuse_shot(res["meta"], scene, every=1, voxel=0.05, ply_path=tmp + "/f.ply",
                           mesh=True)
obj = out["object"]
assert obj.type == "MESH" and "UniK3D Points" in obj.modifiers, obj.type
n = len(obj.data.vertices)
pos = np.zeros(n * 3); obj.data.vertices.foreach_get("co", pos)
assert n == out["points"] and np.median(surface_distance(pos.reshape(-1, 3))) < 1e-3
surf = out["mesh"].data
co = np.zeros(len(surf.vertices) * 3); surf.vertices.foreach_get("co", co)
assert len(surf.polygons) > 100 and np.median(surface_distance(co.reshape(-1, 3))) < 0.01
print("RESULT " + json.dumps({"version": bpy.app.version_string, "points": n}))
'''


def test_blender_42_fused_cloud_is_a_mesh_with_mesh_to_points(tmp_path, run42):
    out = run42(_BLENDER42_FUSE, str(tmp_path / "w"))
    assert out["version"].startswith("4.2") and out["points"] > 1000


def test_chunks_combined_along_the_camera_fuse_with_their_colours(bpy_fresh, tmp_path):
    """Two farm chunks along the tracked camera, combined on the command line: the combined shot
    follows the camera again, and its fused cloud lies on the set in the set's own colours (the
    chunks' colour records were joined, not lost)."""
    from unik3d_blender.cli import video as video_cli
    truth = Truth(n=6)
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    from synth.tracked_shot import keyed_camera as keyed
    keyed(scene, truth)
    tracked = tmp_path / "tracked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(tracked))
    for frames in ([1, 2, 3], [4, 5, 6]):
        bpy.ops.wm.open_mainfile(filepath=str(tracked))
        uvideo.reconstruct_video(str(movie), frames, n_frames=truth.n, cache_dir=tmp_path / "c",
                                 runner=truth_runner(truth), scene=bpy.context.scene,
                                 along_camera="Tracked")
    bad = video_cli.main(["--combine", str(tmp_path / "c"), "--open", str(tracked),
                          "--along-camera", "Nope", "-o", str(tmp_path / "bad.blend")])
    assert bad == 2 and not (tmp_path / "c" / "shot.json").exists()
    out = tmp_path / "shot.blend"
    rc = video_cli.main(["--combine", str(tmp_path / "c"), "--open", str(tracked), "--along-camera",
                         "Tracked", "--fuse", "1", "--fuse-voxel", str(VOXEL), "-o", str(out)])
    assert rc == 0
    bpy.ops.wm.open_mainfile(filepath=str(out))
    fused = next(o for o in bpy.data.objects if o.get("unik3d_fused_voxel") and o.type != "CAMERA"
                 and not (o.type == "MESH" and len(o.data.polygons)))
    pos = _cloud_positions(fused) if fused.type == "POINTCLOUD" else None
    if pos is None:  # 4.2-style vertex mesh
        co = np.zeros(len(fused.data.vertices) * 3)
        fused.data.vertices.foreach_get("co", co)
        pos = co.reshape(-1, 3)
    assert len(pos) > 1000 and np.median(surface_distance(pos)) < 1e-3
    col = np.zeros(len(pos) * 4, np.float32)
    fused.data.attributes["Color"].data.foreach_get("color", col)
    from unik3d_blender.geometry.materials import linear_to_srgb_u8
    got = linear_to_srgb_u8(col.reshape(-1, 4)[:, :3])
    inner = np.all(np.abs(pos * 2.0 % 1.0 - 0.5) < 0.4, 1)
    assert np.mean(np.all(got[inner] == colour(pos[inner]), 1)) > 0.95
