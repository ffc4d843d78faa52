"""The reconstruction as one scene (handoff/scene.py): Pixar's `pxr` opens the USD and finds the
camera with the fitted lens, the mesh with as many points as built and the photo as its
texture, the cloud as UsdGeomPoints with widths and colours, metres and the up axis asked for;
a shot has one time sample per frame equal to its vertices then, and its Alembic re-imports
into Blender with the same per-frame vertices. Fisheyes become the ST-map pinhole and
panoramas are left out, each with a note; bad targets are one line and leave nothing."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.layout_scenes import CASES, render_cases

ROOT = Path(__file__).resolve().parents[1]
pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdShade  # noqa: E402


@pytest.fixture(scope="module")
def gt_cases(tmp_path_factory):
    pytest.importorskip("bpy")
    names = ("room_pinhole", "room_fisheye", "outdoor_pano")
    return render_cases(tmp_path_factory.mktemp("scene_gt"), cases=[c for c in CASES if c[0] in names])


def _build(gt_cases, name: str, **kw):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    return build_from_prediction(load_prediction_file(str(gt_cases[name][0])), name, exact_rig="never", **kw)


def _world_vertices(bpy, obj) -> np.ndarray:
    """The object's evaluated vertices (what it shows) in world space."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    co = np.empty(3 * len(me.vertices), np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    m = np.array(ev.matrix_world, np.float64)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def _prims(stage, kind: str) -> list:
    return [p for p in stage.Traverse() if p.GetTypeName() == kind]


def _to_world(prim, points, time=None) -> np.ndarray:
    cache = UsdGeom.XformCache() if time is None else UsdGeom.XformCache(time)
    m = np.array(cache.GetLocalToWorldTransform(prim), np.float64).T
    return np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]


Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


@pytest.mark.parametrize("ext,up", [(".usdc", None), (".usda", "y"), (".usd", "z")])
def test_photo_usd_has_camera_mesh_texture_and_points(bpy_fresh, gt_cases, tmp_path, ext, up):
    from unik3d_blender.handoff.scene import export_scene
    bpy = bpy_fresh
    made = _build(gt_cases, "room_pinhole", align="floor")
    path = tmp_path / f"scene{ext}"
    notes = export_scene(path, made["collection"], up_axis=up)
    assert notes == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([path.name, "textures"])   # no scratch
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == ("Y" if up == "y" else "Z")
    frame = Y_UP if up == "y" else np.eye(3)
    # The camera: the fitted lens and film back, where the camera stands.
    (cam_prim,) = _prims(stage, "Camera")
    cam = UsdGeom.Camera(cam_prim)
    data = made["camera"].data
    assert cam.GetFocalLengthAttr().Get() / cam.GetHorizontalApertureAttr().Get() == pytest.approx(
        data.lens / data.sensor_width, rel=1e-5)
    gf = cam.GetCamera(Usd.TimeCode.Default())
    w, h = made["rig"]["unik3d_size"]
    assert gf.verticalAperture / gf.horizontalAperture == pytest.approx(h / w, rel=1e-5)
    want = np.array(made["camera"].matrix_world, np.float64)
    got = np.array(UsdGeom.XformCache().GetLocalToWorldTransform(cam_prim), np.float64).T
    assert np.allclose(got[:3, :3], frame @ want[:3, :3], atol=1e-5)
    assert np.allclose(got[:3, 3], frame @ want[:3, 3], atol=1e-5)
    # The mesh: as many points as it shows, where it shows them, with UVs and the photo.
    (mesh_prim,) = _prims(stage, "Mesh")
    mesh = UsdGeom.Mesh(mesh_prim)
    shown = _world_vertices(bpy, made["mesh"])
    pts = _to_world(mesh_prim, mesh.GetPointsAttr().Get())
    assert len(pts) == len(shown) and np.abs(pts - shown @ frame.T).max() < 1e-5
    assert UsdGeom.PrimvarsAPI(mesh_prim).GetPrimvar("st").IsDefined()
    material = UsdShade.MaterialBindingAPI(mesh_prim).ComputeBoundMaterial()[0]
    files = [s.GetAttribute("inputs:file").Get() for s in material.GetPrim().GetChildren()
             if s.GetAttribute("inputs:file")]
    assert len(files) == 1 and os.path.isfile(files[0].resolvedPath)
    assert UsdShade.Shader(material.GetPrim().GetChild("Principled_BSDF")).GetIdAttr().Get() == "UsdPreviewSurface"
    # The cloud: UsdGeomPoints with its widths (the discs' diameters) and display colours.
    (pts_prim,) = _prims(stage, "Points")
    points = UsdGeom.Points(pts_prim)
    cloud = made["points"].data
    n = len(cloud.points) if made["points"].type == "POINTCLOUD" else len(cloud.vertices)
    assert len(points.GetPointsAttr().Get()) == n
    radius = np.empty(n, np.float32)
    cloud.attributes["radius"].data.foreach_get("value", radius)
    assert np.allclose(points.GetWidthsAttr().Get(), 2.0 * radius, rtol=1e-6)
    colour = np.empty(4 * n, np.float32)
    cloud.attributes["Color"].data.foreach_get("color", colour)
    assert np.allclose(points.GetDisplayColorPrimvar().Get(), colour.reshape(-1, 4)[:, :3], atol=1e-6)
    # The scene is as it was.
    assert "displayColor" not in cloud.attributes and bpy.context.scene.unit_settings.scale_length == 1.0


def test_fisheye_becomes_its_stmap_pinhole_and_a_panorama_is_left_out(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera.rays import camera_rays
    from unik3d_blender.handoff.lens import pinhole_props
    from unik3d_blender.handoff.scene import export_scene
    from unik3d_blender.lens.stmap import central_pinhole
    made = _build(gt_cases, "room_fisheye")
    before = (made["camera"].data.name, made["camera"].data.type)
    notes = export_scene(tmp_path / "f.usda", made["collection"])
    assert len(notes) == 1 and "fisheye" in notes[0] and "ST-maps" in notes[0]
    assert (made["camera"].data.name, made["camera"].data.type) == before          # restored
    w, h = made["rig"]["unik3d_size"]
    want = pinhole_props(central_pinhole(camera_rays(made["camera"].data, w, h)))
    stage = Usd.Stage.Open(str(tmp_path / "f.usda"))
    cam = UsdGeom.Camera(_prims(stage, "Camera")[0])
    assert cam.GetFocalLengthAttr().Get() / cam.GetHorizontalApertureAttr().Get() == pytest.approx(
        want["lens"] / want["sensor_width"], rel=1e-5)
    assert cam.GetVerticalApertureOffsetAttr().Get() / cam.GetHorizontalApertureAttr().Get() == pytest.approx(
        want["shift_y"], abs=1e-5)
    pano = _build(gt_cases, "outdoor_pano")
    notes = export_scene(tmp_path / "p.usdc", pano["collection"])
    assert any("panorama" in n and "left out" in n for n in notes)
    stage = Usd.Stage.Open(str(tmp_path / "p.usdc"))
    assert not _prims(stage, "Camera") and _prims(stage, "Mesh") and _prims(stage, "Points")


def test_photo_alembic_reimports_with_the_same_vertices(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.handoff.scene import export_scene
    bpy = bpy_fresh
    made = _build(gt_cases, "room_pinhole", align="floor")
    shown = _world_vertices(bpy, made["mesh"])
    n_points = len(made["points"].data.points) if made["points"].type == "POINTCLOUD" else None
    path = tmp_path / "scene.abc"
    notes = export_scene(path, made["collection"])
    assert any("face-less mesh" in n for n in notes)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.alembic_import(filepath=str(path))
    bpy.context.view_layer.update()
    objs = {o.name: o for o in bpy.data.objects}
    back = _world_vertices(bpy, objs["room_pinhole_Mesh"])
    assert len(back) == len(shown) and np.abs(back - shown).max() < 1e-5
    if n_points is not None:
        assert len(objs["room_pinhole_Points"].data.vertices) == n_points
    assert objs["room_pinhole_Camera"].type == "CAMERA"


def test_bad_targets_are_one_line(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.errors import AddonError
    from unik3d_blender.handoff.scene import export_scene
    made = _build(gt_cases, "room_pinhole")
    for path, up, needle in ((tmp_path / "s.fbx", None, "must end in .usd"),
                             (tmp_path / "no" / "s.usd", None, "does not exist"),
                             (tmp_path / "s.abc", "z", "Alembic files are Y up"),
                             (tmp_path / "s.usd", "x", "up axis must be")):
        with pytest.raises(AddonError) as err:
            export_scene(path, made["collection"], up_axis=up)
        assert needle in str(err.value) and "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


# -- a shot ------------------------------------------------------------------------------------
@pytest.fixture
def shot(bpy_fresh, tmp_path):
    from tests.test_handoff_passes import shot_along_tracked
    from unik3d_blender.video import shot_cloud
    truth, _, summary = shot_along_tracked(bpy_fresh, tmp_path)
    scene = bpy_fresh.context.scene
    shot_cloud.fuse_shot(summary["meta"], scene, every=1, voxel=0.05)
    scene.frame_start, scene.frame_end = 1, truth.n
    objects = summary["objects"]
    frames = {}
    for t in range(1, truth.n + 1):
        scene.frame_set(t)
        frames[t] = (_world_vertices(bpy_fresh, objects["mesh"]), np.array(objects["camera"].matrix_world))
    scene.frame_set(1)
    return objects, frames


def test_shot_usd_has_a_sample_per_frame(shot, tmp_path):
    from unik3d_blender.handoff.scene import export_scene
    objects, frames = shot
    path = tmp_path / "shot.usdc"
    notes = export_scene(path, objects["collection"], frame_range=(1, len(frames)))
    assert any("per-frame point cloud" in n for n in notes)
    stage = Usd.Stage.Open(str(path))
    (mesh_prim,) = _prims(stage, "Mesh")
    attr = UsdGeom.Mesh(mesh_prim).GetPointsAttr()
    assert attr.GetTimeSamples() == [float(t) for t in frames]
    (cam_prim,) = _prims(stage, "Camera")
    for t, (verts, cam) in frames.items():
        assert np.abs(_to_world(mesh_prim, attr.Get(t), t) - verts).max() < 1e-5
        got = np.array(UsdGeom.XformCache(t).GetLocalToWorldTransform(cam_prim), np.float64).T
        assert np.allclose(got, cam, atol=1e-5)
    fused = [p for p in _prims(stage, "Points") if "Fused" in str(p.GetPath())]
    assert len(fused) == 1 and len(UsdGeom.Points(fused[0]).GetPointsAttr().Get()) > 1000


def test_shot_alembic_reimports_with_the_same_vertices_per_frame(shot, tmp_path):
    import bpy

    from unik3d_blender.handoff.scene import export_scene
    objects, frames = shot
    path = tmp_path / "shot.abc"
    export_scene(path, objects["collection"], frame_range=(1, len(frames)))
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.alembic_import(filepath=str(path))
    scene = bpy.context.scene
    mesh = bpy.data.objects["plate_Mesh"]
    assert any(m.type == "MESH_SEQUENCE_CACHE" for m in mesh.modifiers)
    for t, (verts, _) in frames.items():
        scene.frame_set(t)
        assert np.abs(_world_vertices(bpy, mesh) - verts).max() < 1e-5


# -- the command lines ----------------------------------------------------------------------------
def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "unik3d_blender", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)


def test_image_command_line_writes_passes_and_scene(gt_cases, tmp_path):
    pytest.importorskip("PIL")
    from PIL import Image
    npz = gt_cases["room_fisheye"][0]
    image = tmp_path / "photo.png"
    Image.fromarray(np.load(npz)["image"]).save(image)
    res = _cli(str(image), "--from-prediction", str(npz), "-o", str(tmp_path / "out.blend"),
               "--passes", str(tmp_path / "out.exr"), "--export-scene", str(tmp_path / "out.usdc"),
               "--up-axis", "y", "--passes-half")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "written as the pinhole its ST-maps undistort to" in res.stderr
    for name in ("out.blend", "out.exr", "out.usdc"):
        assert (tmp_path / name).is_file()
    assert UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(tmp_path / "out.usdc"))) == "Y"
    import OpenEXR
    head = OpenEXR.File(str(tmp_path / "out.exr")).header()
    assert head["unik3d/upAxis"] == "Y" and "worldToNDC" in head


@pytest.mark.parametrize("extra,needle", [
    (("--export-scene", "X/s.fbx"), "must end in .usd"),
    (("--export-scene", "X/s.abc", "--up-axis", "z"), "Alembic files are Y up"),
    (("--passes", "X/p.png"), "must end in .exr"),
    (("--passes", "X/missing/p.exr"), "does not exist"),
    (("--passes-half",), "--passes-half needs --passes"),
])
def test_image_command_line_refuses_bad_targets(gt_cases, tmp_path, extra, needle):
    npz = gt_cases["room_pinhole"][0]
    image = tmp_path / "photo.png"
    image.write_bytes(b"\x89PNG\r\n\x1a\n")   # never read: the refusal comes first
    args = [a.replace("X/", str(tmp_path) + "/") for a in extra]
    res = _cli(str(image), "--from-prediction", str(npz), "-o", str(tmp_path / "out.blend"), *args)
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr[-1500:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["photo.png"]


@pytest.mark.parametrize("extra,needle", [
    (("--passes-half",), "--passes-half needs --passes DIR"),
    (("--passes", "X/nope"), "folder does not exist"),
    (("--combine", "X", "--passes", "X"), "with each chunk's run"),
    (("--export-scene", "X/s.obj"), "must end in .usd"),
])
def test_video_command_line_refuses_bad_targets(tmp_path, extra, needle):
    movie = tmp_path / "clip.mp4"
    movie.write_bytes(b"")
    args = [a.replace("X", str(tmp_path)) for a in extra]
    lead = [] if "--combine" in args else [str(movie), "--frames", "1-2"]
    res = _cli(*lead, *args, "-o", str(tmp_path / "shot.blend"))
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr[-1500:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]


# -- Blender 4.2 LTS: no point clouds in its USD exporter -----------------------------------------
_BLENDER42 = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
import bpy
from unik3d_blender.errors import AddonError
from unik3d_blender.handoff.scene import export_scene
from unik3d_blender.pipeline.build import build_from_prediction
from unik3d_blender.pipeline.prediction_file import load_prediction_file
bpy.ops.wm.read_homefile(use_empty=True)
made = build_from_prediction(load_prediction_file(sys.argv[2]), "scan", exact_rig="never")
out = {"notes": export_scene(sys.argv[3] + "/s.usda", made["collection"], up_axis="y"),
       "usd": export_scene(sys.argv[3] + "/s.usd", made["collection"]),
       "abc": export_scene(sys.argv[3] + "/s.abc", made["collection"])}
try:
    export_scene(sys.argv[3] + "/s.usdc", made["collection"])
except AddonError as exc:
    out["usdc"] = str(exc)
out["n"] = len(made["points"].data.vertices)
print("RESULT " + json.dumps(out))
'''


def test_blender42_usd_gets_its_points_added(run42, gt_cases, tmp_path):
    out = run42(_BLENDER42, str(gt_cases["room_pinhole"][0]), str(tmp_path))
    assert any("UsdGeomPoints by UniK3D" in n for n in out["notes"])
    assert "writes no point clouds" in out["usdc"] and not (tmp_path / "s.usdc").exists()
    for name in ("s.usda", "s.usd"):
        stage = Usd.Stage.Open(str(tmp_path / name))
        (pts,) = _prims(stage, "Points")
        p = UsdGeom.Points(pts)
        assert len(p.GetPointsAttr().Get()) == out["n"] == len(p.GetWidthsAttr().Get())
        assert len(p.GetDisplayColorPrimvar().Get()) == out["n"]
        assert _prims(stage, "Camera") and _prims(stage, "Mesh")
    assert UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(tmp_path / "s.usda"))) == "Y"
    assert (tmp_path / "s.abc").stat().st_size > 1000


def test_video_command_line_writes_passes_per_frame_and_the_shot(tmp_path, fixture_checkpoint):
    """The real worker on the fixture network, two frames: one passes EXR per frame numbered as
    the plate, and the shot as USD with a time sample per frame."""
    pytest.importorskip("torch")
    pytest.importorskip("av")
    from synth.tracked_shot import make_clip
    movie = make_clip(tmp_path / "plate.mkv", n=4)
    (tmp_path / "passes").mkdir()
    res = _cli(str(movie), "--frames", "2-3", "--weights", str(fixture_checkpoint("vits")),
               "--resolution-level", "0", "--passes", str(tmp_path / "passes"),
               "--export-scene", str(tmp_path / "shot.usda"), "--up-axis", "y",
               "-o", str(tmp_path / "shot.blend"))
    assert res.returncode == 0, res.stderr[-2000:]
    assert sorted(os.listdir(tmp_path / "passes")) == ["plate.0002.exr", "plate.0003.exr"]
    import OpenEXR
    head = OpenEXR.File(str(tmp_path / "passes" / "plate.0002.exr")).header()
    assert head["unik3d/upAxis"] == "Y" and "worldToNDC" in head and head["unik3d/frame"] == "2"
    stage = Usd.Stage.Open(str(tmp_path / "shot.usda"))
    (mesh,) = _prims(stage, "Mesh")
    assert UsdGeom.Mesh(mesh).GetPointsAttr().GetTimeSamples() == [2.0, 3.0]
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert not list((tmp_path / "plate_unik3d").glob("work_*/*.npz"))   # kept for the passes only
