"""Compositing passes (handoff/): on ground-truth renders of a pinhole, two fisheyes and two
panoramas, the EXR read back by the OpenEXR bindings holds the truth (Z and distance within
1e-4 relative, P the true world points, alpha 0 exactly where there is no surface, N within 1°
on the floor), its header's camera matrices map P back to the camera and to the pixels, Blender's
compositor reads the same values, the Layout panel's Write Passes gives the same file from the
mesh, and a shot writes one file per frame numbered as the plate."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from synth.layout_scenes import CASES, render_cases

OpenEXR = pytest.importorskip("OpenEXR")
CV_TO_BLENDER = np.array([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def gt_cases(tmp_path_factory):
    pytest.importorskip("bpy")
    return render_cases(tmp_path_factory.mktemp("passes_gt"), cases=CASES)


def _read(path) -> tuple[dict, dict]:
    f = OpenEXR.File(str(path), separate_channels=True)
    return {k: np.asarray(c.pixels) for k, c in f.channels().items()}, f.header()


def _vec(ch: dict, name: str) -> np.ndarray:
    return np.stack([ch[f"{name}.X"], ch[f"{name}.Y"], ch[f"{name}.Z"]], -1).astype(np.float64)


def _build(gt_cases, name: str, **kw):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    return build_from_prediction(load_prediction_file(str(gt_cases[name][0])), name, exact_rig="never", **kw)


def _truth(gt_cases, name: str):
    path, info = gt_cases[name]
    g = np.load(path)
    rays, dist = g["rays"].astype(np.float64), g["distance"].astype(np.float64)
    surface = np.isfinite(dist) & np.isfinite(rays).all(-1)
    points = rays * dist[..., None]
    cam = np.array(info["pose"]["matrix_world"], np.float64)
    world = (points * CV_TO_BLENDER) @ cam[:3, :3].T + cam[:3, 3]
    return surface, points, dist, world, cam


def _project(matrix: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Imath row-vector convention, as the OpenEXR standard attributes are written."""
    h = np.concatenate([world, np.ones(world.shape[:-1] + (1,))], -1) @ np.asarray(matrix, np.float64)
    return h


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_passes_hold_the_ground_truth(bpy_fresh, gt_cases, tmp_path, name):
    out = tmp_path / f"{name}.exr"
    made = _build(gt_cases, name, align="floor", passes=str(out))
    ch, head = _read(out)
    assert sorted(ch) == sorted(["R", "G", "B", "A", "Z", "distance", "P.X", "P.Y", "P.Z",
                                 "N.X", "N.Y", "N.Z", "confidence"])
    assert all(v.dtype == np.float32 for v in ch.values())
    surface, points, dist, world, gt_cam = _truth(gt_cases, name)
    assert ch["Z"].shape == surface.shape
    # Alpha is 0 exactly where there is no surface (sky; outside the fisheye's circle).
    assert set(np.unique(ch["A"])) <= {0.0, 1.0}
    assert np.array_equal(ch["A"] > 0.5, surface)
    z = points[..., 2]
    assert np.all(np.abs(ch["Z"][surface] - z[surface]) <= 1e-4 * np.abs(z[surface]) + 1e-7)
    assert np.all(np.abs(ch["distance"][surface] - dist[surface]) <= 1e-4 * dist[surface])
    assert np.all(ch["Z"][~surface] == 1e10) and np.all(ch["distance"][~surface] == 1e10)
    # P: the true world points, in the rig's world (the floor align placed it): the synth world
    # is carried to ours by our camera's pose against the true one.
    ours = np.array(made["camera"].matrix_world, np.float64)
    carry = ours @ np.linalg.inv(gt_cam)
    want = world @ carry[:3, :3].T + carry[:3, 3]
    P = _vec(ch, "P")
    err = np.linalg.norm(P[surface] - want[surface], axis=-1)
    assert np.all(err <= 1e-4 * dist[surface])
    # worldToCamera: back to the camera frame (RenderMan: x right, y up, z forward).
    cam = _project(head["worldToCamera"], P)
    cam_err = np.linalg.norm(cam[..., :3][surface] - (points * [1.0, -1.0, 1.0])[surface], axis=-1)
    assert np.all(cam_err <= 1e-4 * dist[surface])
    # worldToNDC: the pixel centres for a pinhole; the ST-map pinhole for a fisheye; none for
    # a panorama (said in the header).
    h, w = surface.shape
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    group = gt_cases[name][1]["group"]
    if group == "pano":
        assert "worldToNDC" not in head and "no worldToNDC" in head["unik3d/lens"]
        return
    ndc = _project(head["worldToNDC"], P)
    ndc = ndc[..., :2] / ndc[..., 3:]
    if group == "pinhole":
        assert np.abs(ndc[..., 0][surface] * w - cols[surface]).max() < 0.01
        assert np.abs(ndc[..., 1][surface] * h - rows[surface]).max() < 0.01
    else:
        from unik3d_blender.camera.rays import camera_rays
        from unik3d_blender.lens.stmap import central_pinhole
        assert "ST-maps" in head["unik3d/lens"]
        ph = central_pinhole(camera_rays(made["camera"].data, w, h))
        front = surface & (points[..., 2] > 0.05 * dist)
        px = ph.project(points)
        # P is float32: through a pinhole, rays up to 87° off its axis magnify that rounding
        # (to ~1e-3 px; under 1e-4 px within 70°), whichever way the floor turned the rig.
        assert np.abs(ndc[..., 0][front] * w - px[..., 0][front]).max() < 2e-3
        assert np.abs(ndc[..., 1][front] * h - px[..., 1][front]).max() < 2e-3


@pytest.mark.parametrize("name", ["room_pinhole", "outdoor_fisheye", "room_pano"])
def test_normals_on_the_floor_are_its_normal(bpy_fresh, gt_cases, tmp_path, name):
    out = tmp_path / "n.exr"
    made = _build(gt_cases, name, passes=str(out))      # level: the floor is tilted in our world
    ch, _ = _read(out)
    surface, _, _, world, gt_cam = _truth(gt_cases, name)
    floor = surface & (np.abs(world[..., 2]) < 1e-4)
    inner = floor.copy()                                  # away from the floor's edges
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= np.roll(np.roll(floor, dy, 0), dx, 1)
    inner[[0, -1]] = inner[:, [0, -1]] = False
    assert inner.sum() > 500
    ours = np.array(made["camera"].matrix_world, np.float64)
    up = (ours @ np.linalg.inv(gt_cam))[:3, :3] @ [0.0, 0.0, 1.0]
    N = _vec(ch, "N")[inner]
    angle = np.degrees(np.arccos(np.clip(N @ up, -1.0, 1.0)))
    assert angle.max() < 1.0
    assert np.allclose(np.linalg.norm(_vec(ch, "N")[~surface], axis=-1), 0.0)


def test_half_floats_and_y_up(bpy_fresh, gt_cases, tmp_path):
    z_up, y_up = tmp_path / "z.exr", tmp_path / "y.exr"
    made = _build(gt_cases, "room_pinhole", align="floor", passes=str(z_up))
    _build(gt_cases, "room_pinhole", align="floor", passes=str(y_up), passes_half=True, up_axis="y")
    a, ha = _read(z_up)
    b, hb = _read(y_up)
    assert all(v.dtype == np.float16 for v in b.values())
    assert ha["unik3d/upAxis"] == "Z" and hb["unik3d/upAxis"] == "Y"
    P, Q = _vec(a, "P"), _vec(b, "P")
    # Blender's Z-up world → Y up as its exporters write it: (x, y, z) → (x, z, −y).
    assert np.allclose(Q, np.stack([P[..., 0], P[..., 2], -P[..., 1]], -1), rtol=2e-3, atol=2e-3)
    assert np.allclose(_project(hb["worldToCamera"], Q)[..., :3], _project(ha["worldToCamera"], P)[..., :3],
                       rtol=2e-3, atol=5e-3)
    assert made["rig"].name in [o.name for o in bpy_fresh.data.objects]


def test_blender_compositor_reads_the_same_values(bpy_fresh, gt_cases, tmp_path):
    bpy = bpy_fresh
    scene = bpy.context.scene
    if not hasattr(scene, "compositing_node_group"):
        pytest.skip("the compositor node group API is Blender 5.0's")
    src = tmp_path / "p.exr"
    _build(gt_cases, "outdoor_fisheye", passes=str(src))
    ch, _ = _read(src)
    img = bpy.data.images.load(str(src))
    tree = bpy.data.node_groups.new("check", "CompositorNodeTree")
    scene.compositing_node_group = tree
    node = tree.nodes.new("CompositorNodeImage")
    node.image = img
    # The names Blender's Image node shows for our channels.
    assert {"Combined", "Alpha", "Depth", "P", "N", "distance", "confidence"} <= {s.name for s in node.outputs}
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.directory, out.file_name = str(tmp_path / "comp"), "c_"
    out.format.file_format, out.format.color_depth = "OPEN_EXR_MULTILAYER", "32"
    out.file_output_items.clear()
    for name in ("Depth", "P", "N", "distance", "confidence", "Alpha"):
        sock = node.outputs[name]
        out.file_output_items.new("VECTOR" if sock.type == "VECTOR" else "FLOAT", name)
        tree.links.new(sock, out.inputs[name])
    h, w = ch["Z"].shape
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = w, h, 100
    scene.render.engine = "BLENDER_WORKBENCH"
    bpy.ops.render.render(write_still=False)
    got = {}
    for part in OpenEXR.File(str(tmp_path / "comp" / "c_.exr"), separate_channels=True).parts:
        got.update({k: np.asarray(c.pixels) for k, c in part.channels.items()})
    pairs = {"Depth.V": "Z", "distance.V": "distance", "confidence.V": "confidence", "Alpha.V": "A",
             **{f"{p}.{a}": f"{p}.{a}" for p in "PN" for a in "XYZ"}}
    for theirs, ours in pairs.items():
        assert np.array_equal(got[theirs], ch[ours]), theirs


def test_write_passes_button_matches_the_prediction_at_mesh_step_1(bpy_fresh, gt_cases, tmp_path):
    bpy = bpy_fresh
    import unik3d_blender
    full = tmp_path / "full.exr"
    made = _build(gt_cases, "outdoor_pinhole", align="floor", mesh_step=1, passes=str(full))
    from unik3d_blender.layout import placement
    placement.scale_rig(made["rig"], 1.5)          # Set Scale after the build: the button sees it
    unik3d_blender.register()
    try:
        bpy.context.view_layer.objects.active = made["mesh"]
        assert bpy.ops.unik3d.write_passes(filepath=str(tmp_path / "ui.exr")) == {"FINISHED"}
        with pytest.raises(RuntimeError, match="must end in .exr"):
            bpy.ops.unik3d.write_passes(filepath=str(tmp_path / "ui.png"))
    finally:
        unik3d_blender.unregister()
    a, _ = _read(full)
    b, hb = _read(tmp_path / "ui.exr")
    assert np.array_equal(a["A"], b["A"]) and "every 1 pixels" in hb["unik3d/source"]
    ok = a["A"] > 0.5
    assert np.allclose(b["Z"][ok], 1.5 * a["Z"][ok], rtol=1e-5)
    assert np.allclose(_vec(b, "N")[ok], _vec(a, "N")[ok], atol=1e-4)
    assert np.allclose(b["R"], a["R"]) and np.allclose(b["confidence"], a["confidence"])


def test_bad_targets_are_one_line_and_build_nothing(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.errors import AddonError
    before = len(bpy_fresh.data.objects)
    for bad, needle in ((tmp_path / "p.png", "must end in .exr"), (tmp_path / "no" / "p.exr", "does not exist"),
                        (tmp_path, "must end in .exr")):
        with pytest.raises(AddonError) as err:
            _build(gt_cases, "room_pinhole", passes=str(bad))
        assert needle in str(err.value) and "\n" not in str(err.value)
    assert len(bpy_fresh.data.objects) == before and not list(tmp_path.glob("*.exr*"))


def test_exr_writer_round_trips_channels_and_attributes(tmp_path):
    from unik3d_blender.handoff import exr
    rng = np.random.default_rng(3)
    h, w = 37, 53                                # not a multiple of a ZIP block
    data = {"Z": rng.random((h, w), np.float32) * 100, "a.long.layer.name.X": rng.random((h, w), np.float32),
            "R": rng.random((h, w), np.float32)}
    m = rng.random((4, 4)).astype(np.float32)
    for codec in (exr.COMPRESSION_ZIP, exr.COMPRESSION_NONE):
        path = tmp_path / f"t{codec}.exr"
        chans = [exr.Channel("Z"), exr.Channel("a.long.layer.name.X"), exr.Channel("R", exr.HALF)]
        exr.write(path, w, h, chans, lambda a, b: {k: v[a:b] for k, v in data.items()},
                  {"worldToCamera": ("m44f", m), "software": ("string", "test"), "n": ("int", 7)},
                  compression=codec)
        ch, head = _read(path)
        assert np.array_equal(ch["Z"], data["Z"]) and np.array_equal(ch["a.long.layer.name.X"],
                                                                       data["a.long.layer.name.X"])
        assert ch["R"].dtype == np.float16 and np.allclose(ch["R"], data["R"], atol=1e-3)
        assert np.array_equal(head["worldToCamera"], m) and head["software"] == "test" and head["n"] == 7
    with pytest.raises(ValueError, match="same name"):
        exr.write(tmp_path / "x.exr", w, h, [exr.Channel("Z"), exr.Channel("Z")], lambda a, b: {})


def test_normals_and_mesh_resampling_are_exact_on_a_plane():
    from unik3d_blender.geometry.sampling import sample_indices
    from unik3d_blender.handoff import passes
    h, w = 30, 41
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / 30.0, (v - h / 2) / 30.0, np.ones_like(u)], -1)
    n = np.array([0.2, -0.5, -0.84])
    n /= np.linalg.norm(n)
    t = 3.0 / -(rays @ n)                       # the plane n·p + 3 = 0, facing the camera
    points = rays * t[..., None]
    got = passes.normals(points)
    assert np.abs(got - n).max() < 1e-9
    # A grid every 4th pixel, all triangles present: linear on the triangles stays on the plane
    # and is exact at the grid pixels.
    rows, cols = sample_indices(h, 4), sample_indices(w, 4)
    grid = points[rows][:, cols]
    faces = np.ones((len(rows) - 1, len(cols) - 1, 2), bool)
    pts, _, _ = passes.grid_rows(rows, cols, grid, None, faces, w)(0, h)
    assert np.abs(pts @ n + 3.0).max() < 1e-9
    assert np.abs(pts[rows][:, cols] - grid).max() < 1e-12
    # A cut cell falls back to the nearest grid vertex.
    faces[1, 1] = False
    pts, _, _ = passes.grid_rows(rows, cols, grid, None, faces, w)(0, h)
    assert np.allclose(pts[rows[1] + 1, cols[1] + 1], grid[1, 1])


# -- a shot --------------------------------------------------------------------------------------
def shot_along_tracked(bpy, tmp_path, n: int = 4, **options):
    """A shot of the analytic set, its exact predictions, along the keyed camera "Tracked";
    returns (truth, movie, summary)."""
    pytest.importorskip("av")
    from synth.moving_set import Truth, truth_runner
    from synth.tracked_shot import keyed_camera, make_clip
    from unik3d_blender import video as uvideo
    truth = Truth(n=n)
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    keyed_camera(scene, truth)
    summary = uvideo.reconstruct_video(str(movie), None, n_frames=truth.n, cache_dir=tmp_path / "c",
                                       runner=truth_runner(truth, emit_confidence=True), scene=scene,
                                       along_camera="Tracked", **options)
    return truth, movie, summary


def test_shot_writes_one_file_per_frame_numbered_as_the_plate(bpy_fresh, tmp_path):
    from synth.moving_set import truth_runner
    from unik3d_blender import video as uvideo
    from unik3d_blender.errors import AddonError
    folder = tmp_path / "passes"
    folder.mkdir()
    truth, movie, summary = shot_along_tracked(bpy_fresh, tmp_path, passes=str(folder))
    scene = bpy_fresh.context.scene
    names = sorted(os.listdir(folder))
    assert names == [f"plate.{i:04d}.exr" for i in range(1, truth.n + 1)]
    assert [Path(p).name for p in summary["passes"]] == names
    # The per-frame predictions kept for the passes are gone again.
    assert not any(Path(tmp_path / "c").glob("work_*/frame_*.npz"))
    w, h = truth.width, truth.height
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    for v, name in enumerate(names, start=1):
        ch, head = _read(folder / name)
        P = _vec(ch, "P").reshape(-1, 3)
        assert np.abs(P - truth.world_points(v)).max() < 1e-5          # along the tracked camera
        assert np.allclose(ch["Z"], truth.prediction(v)["points"][..., 2], rtol=1e-6)
        ndc = _project(head["worldToNDC"], P)
        ndc = ndc[:, :2] / ndc[:, 3:]
        assert np.abs(ndc[:, 0] * w - cols.ravel()).max() < 1e-3
        assert np.abs(ndc[:, 1] * h - rows.ravel()).max() < 1e-3
        assert head["unik3d/frame"] == str(v)
    # A second run over the same cache cannot write passes for frames whose predictions are gone.
    with pytest.raises(AddonError, match="did not keep their predictions") as err:
        uvideo.reconstruct_video(str(movie), None, n_frames=truth.n, cache_dir=tmp_path / "c",
                                 runner=truth_runner(truth), scene=scene, along_camera="Tracked",
                                 passes=str(folder))
    assert "\n" not in str(err.value)


def test_image_sequence_frames_keep_their_numbers():
    from unik3d_blender.handoff.shot_passes import file_name, plate_number

    class Seq:
        kind = "SEQUENCE"
        video = [f"/plates/sh010_plate.{n}.png" for n in range(1001, 1005)]

    class Movie:
        kind = "MOVIE"
        video = "/plates/sh010.mov"

    assert plate_number(Seq, 3) == 1003 and plate_number(Movie, 3) == 3
    assert file_name("sh010 plate.mov", 7) == "sh010_plate.0007.exr"
    assert file_name("x", 12345) == "x.12345.exr"
