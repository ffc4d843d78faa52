"""Set Floor from Selection and Set Scale from Two Points on built rigs: geometry against the
ground truth of a synthetic render, and bad input (too few or collinear vertices, a zero or
negative distance) as one line with the scene unchanged."""
from __future__ import annotations

import math

import numpy as np
import pytest

from synth.layout_scenes import render_cases, truth_up_cv, wall_prediction


@pytest.fixture(scope="module")
def gt_cases(tmp_path_factory):
    pytest.importorskip("bpy")
    names = ("room_pinhole", "outdoor_pano")
    from synth.layout_scenes import CASES
    return render_cases(tmp_path_factory.mktemp("layout_ops_gt"), cases=[c for c in CASES if c[0] in names])


def _build(name_or_path, gt_cases=None, **kw):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    path = gt_cases[name_or_path][0] if gt_cases is not None else name_or_path
    return build_from_prediction(load_prediction_file(path), "scan", exact_rig="never", **kw)


def _coords(obj) -> np.ndarray:
    data = obj.data
    n = len(data.vertices) if obj.type == "MESH" else len(data.points)
    buf = np.empty(n * 3, np.float32)
    data.attributes["position"].data.foreach_get("vector", buf)
    return buf.reshape(-1, 3).astype(np.float64)


def _world(obj) -> np.ndarray:
    m = np.array(obj.matrix_world, np.float64)
    return _coords(obj) @ m[:3, :3].T + m[:3, 3]


def _select(obj, indices) -> None:
    sel = np.zeros(len(obj.data.vertices), bool)
    sel[list(indices)] = True
    obj.data.vertices.foreach_set("select", sel)


def _snapshot(made) -> dict:
    rig = made["rig"]
    return {"rig": np.array(rig.matrix_world).tolist(), "props": {k: str(rig[k]) for k in rig.keys()},
            "mesh": _coords(made["mesh"]).tolist(), "points": _coords(made["points"]).tolist(),
            "clip": (made["camera"].data.clip_start, made["camera"].data.clip_end)}


def test_set_floor_from_selection_recovers_the_true_floor(bpy_fresh, gt_cases):
    from unik3d_blender.layout import placement as layout
    path, info = gt_cases["room_pinhole"]
    made = _build("room_pinhole", gt_cases)            # level: the floor is on a slope
    mesh = made["mesh"]
    cv = _coords(mesh) @ np.diag([1.0, -1.0, -1.0])
    up, h = truth_up_cv(info), info["pose"]["height"]
    on_floor = np.flatnonzero(np.abs(cv @ up + h) < 1e-3)
    assert len(on_floor) > 100
    _select(mesh, np.random.default_rng(0).choice(on_floor, 12, replace=False))
    note = layout.set_floor_from_selection(mesh)
    assert note.startswith("floor set from 12 vertices")
    m = np.array(made["camera"].matrix_world, np.float64)
    up_world = m[:3, :3] @ (np.diag([1.0, -1.0, -1.0]) @ up)
    assert math.degrees(math.acos(min(1.0, up_world[2]))) < 0.05
    assert abs(m[2, 3] - h) < 1e-3 * h
    assert abs(np.percentile(_world(mesh)[:, 2], 1)) < 0.01


def test_set_floor_operator_in_edit_mode(bpy_fresh, gt_cases):
    import addon_utils
    import bmesh
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    try:
        path, info = gt_cases["room_pinhole"]
        made = _build("room_pinhole", gt_cases)
        mesh = made["mesh"]
        cv = _coords(mesh) @ np.diag([1.0, -1.0, -1.0])
        floor_ids = np.flatnonzero(np.abs(cv @ truth_up_cv(info) + info["pose"]["height"]) < 1e-3)
        on_floor = set(floor_ids[:: max(1, len(floor_ids) // 6)].tolist())   # spread over the image
        bpy_fresh.context.view_layer.objects.active = mesh
        mesh.select_set(True)
        bpy_fresh.ops.object.mode_set(mode="EDIT")
        bm = bmesh.from_edit_mesh(mesh.data)
        for v in bm.verts:
            v.select = v.index in on_floor
        bmesh.update_edit_mesh(mesh.data)
        assert bpy_fresh.ops.unik3d.set_floor_from_selection() == {"FINISHED"}
        bpy_fresh.ops.object.mode_set(mode="OBJECT")
        assert made["rig"]["unik3d_align"] == "floor"
        from unik3d_blender.ui import settings as addon_settings
        assert addon_settings.get_settings()["align"] == "AUTO"     # new reconstructions: auto
        assert bpy_fresh.ops.unik3d.reconstruct_image.get_rna_type().properties["align"].default == "DEFAULT"
        assert abs(made["camera"].matrix_world[2][3] - info["pose"]["height"]) < 0.02 * info["pose"]["height"]
    finally:
        addon_utils.disable("unik3d_blender", default_set=True)


def test_scale_from_two_points_rescales_everything_about_the_camera(bpy_fresh, gt_cases):
    from unik3d_blender.layout import placement as layout
    made = _build("outdoor_pano", gt_cases, align="floor")
    mesh, cloud, cam, rig = made["mesh"], made["points"], made["camera"], made["rig"]
    before = _snapshot(made)
    radius = np.empty(len(cloud.data.points), np.float32)
    cloud.data.attributes["radius"].data.foreach_get("value", radius)
    a, b = 10, len(mesh.data.vertices) // 2
    co = _coords(mesh)
    now = float(np.linalg.norm(co[a] - co[b]))
    _select(mesh, (a, b))
    factor = layout.set_scale_from_two_points(mesh, 2.5 * now)
    assert factor == pytest.approx(2.5)
    assert np.allclose(_coords(mesh), 2.5 * np.array(before["mesh"]), rtol=1e-5, atol=1e-5)
    assert np.allclose(_coords(cloud), 2.5 * np.array(before["points"]), rtol=1e-5, atol=1e-5)
    radius2 = np.empty_like(radius)
    cloud.data.attributes["radius"].data.foreach_get("value", radius2)
    assert np.allclose(radius2, 2.5 * radius, rtol=1e-5)
    assert cam.data.clip_start == pytest.approx(2.5 * before["clip"][0])
    assert cam.data.clip_end == pytest.approx(2.5 * before["clip"][1])
    assert rig["unik3d_scale"] == pytest.approx(2.5)
    # Floor-aligned: the floor stays on Z = 0, the camera's height scales.
    h0 = before["rig"][2][3]
    assert rig.matrix_world[2][3] == pytest.approx(2.5 * h0, rel=1e-5)
    assert rig["unik3d_camera_height"] == pytest.approx(2.5 * h0, rel=1e-5)
    assert abs(np.percentile(_world(mesh)[:, 2], 1)) < 0.02 * 2.5 * h0
    # The camera still sees every vertex along the same ray (scaled about its centre).
    assert np.allclose(np.array(rig.matrix_world)[:3, :3], np.array(before["rig"])[:3, :3], atol=1e-6)


def test_headless_scale_matches_the_operator(bpy_fresh, gt_cases):
    one = _coords(_build("room_pinhole", gt_cases)["mesh"])
    made = _build("room_pinhole", gt_cases, scale=0.5)
    assert np.allclose(_coords(made["mesh"]), 0.5 * one, rtol=1e-5, atol=1e-6)
    assert made["rig"]["unik3d_scale"] == pytest.approx(0.5)


@pytest.mark.parametrize("count", [0, 2])
def test_floor_needs_three_vertices(bpy_fresh, gt_cases, count):
    from unik3d_blender.layout import placement as layout
    from unik3d_blender.errors import AddonError
    made = _build("room_pinhole", gt_cases)
    _select(made["mesh"], range(count))
    before = _snapshot(made)
    with pytest.raises(AddonError) as err:
        layout.set_floor_from_selection(made["mesh"])
    assert str(err.value) == f"Set Floor from Selection needs at least 3 selected vertices, got {count}"
    assert _snapshot(made) == before


def test_floor_refuses_collinear_vertices(bpy_fresh, tmp_path):
    from unik3d_blender.layout import placement as layout
    from unik3d_blender.errors import AddonError
    # One image row of a pinhole looking at a flat wall lies on a straight line.
    made = _build(wall_prediction(tmp_path / "wall.npz"), mesh_step=1)
    mesh = made["mesh"]
    width = made["rig"]["unik3d_size"][0]
    _select(mesh, (width * 65 + 3, width * 65 + 40, width * 65 + 90))
    before = _snapshot(made)
    with pytest.raises(AddonError, match="collinear") as err:
        layout.set_floor_from_selection(mesh)
    assert "\n" not in str(err.value)
    assert _snapshot(made) == before


@pytest.mark.parametrize("distance", [0.0, -1.0, float("nan")])
def test_scale_refuses_a_non_positive_distance(bpy_fresh, gt_cases, distance):
    from unik3d_blender.layout import placement as layout
    from unik3d_blender.errors import AddonError
    made = _build("room_pinhole", gt_cases)
    _select(made["mesh"], (0, 50))
    before = _snapshot(made)
    with pytest.raises(AddonError, match="the real distance between the two points must be a positive number"):
        layout.set_scale_from_two_points(made["mesh"], distance)
    assert _snapshot(made) == before


def test_scale_needs_exactly_two_vertices(bpy_fresh, gt_cases):
    from unik3d_blender.layout import placement as layout
    from unik3d_blender.errors import AddonError
    made = _build("room_pinhole", gt_cases)
    _select(made["mesh"], (0, 5, 9))
    before = _snapshot(made)
    with pytest.raises(AddonError, match="needs exactly 2 selected vertices, got 3"):
        layout.set_scale_from_two_points(made["mesh"], 1.0)
    assert _snapshot(made) == before


def test_cli_scale_and_bad_scale(gt_cases, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path
    from synth.writer import write_png
    root = Path(__file__).resolve().parents[1]
    path, info = gt_cases["outdoor_pano"]
    image = tmp_path / "plate.png"
    write_png(image, np.load(path)["image"])
    env = dict(os.environ, PYTHONPATH=str(root))

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(path),
                               "--exact-rig", "never", *args], capture_output=True, text=True, timeout=300,
                              cwd=tmp_path, env=env)
    res = cli("--align", "floor", "--scale", "2", "-o", str(tmp_path / "a.blend"))
    assert res.returncode == 0, res.stderr[-2000:]
    h = info["pose"]["height"]
    assert f"camera {h:.2f} m above it" in res.stderr
    import bpy
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "a.blend"))
    rig = next(o for o in bpy.data.objects if o.get("unik3d_align"))
    assert rig["unik3d_scale"] == pytest.approx(2.0)
    assert rig.matrix_world[2][3] == pytest.approx(2 * h, rel=0.02)
    bad = cli("--scale", "-1", "-o", str(tmp_path / "b.blend"))
    assert bad.returncode == 2 and bad.stderr.strip() == "error: scale must be a positive number, got -1"
    assert not (tmp_path / "b.blend").exists()
