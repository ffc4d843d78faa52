"""The rig camera through Blender's FBX, Alembic and USD exporters: re-imported in Blender, each
gives the same lens, film back, shift and world transform (the floor align applied); bad
targets are one line with the scene unchanged."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.layout_scenes import CASES, render_cases

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gt_cases(tmp_path_factory):
    pytest.importorskip("bpy")
    return render_cases(tmp_path_factory.mktemp("export_gt"),
                        cases=[c for c in CASES if c[0] in ("room_pinhole", "room_fisheye")])


def _build(gt_cases, name="room_pinhole", **kw):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    return build_from_prediction(load_prediction_file(gt_cases[name][0]), name, exact_rig="never", **kw)


def _import(bpy, path: Path):
    before = set(bpy.data.objects)
    ext = path.suffix.lower()
    if ext == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(path))
    elif ext == ".abc":
        bpy.ops.wm.alembic_import(filepath=str(path))
    else:
        bpy.ops.wm.usd_import(filepath=str(path))
    bpy.context.view_layer.update()
    cams = [o for o in bpy.data.objects if o not in before and o.type == "CAMERA"]
    assert len(cams) == 1, [o.name for o in bpy.data.objects if o not in before]
    return cams[0]


def _horizontal_sensor(data, width: int, height: int) -> float:
    fit = data.sensor_fit
    if fit == "AUTO":
        fit = "HORIZONTAL" if width >= height else "VERTICAL"
    return data.sensor_width if fit == "HORIZONTAL" else data.sensor_height * width / height


@pytest.mark.parametrize("ext", [".fbx", ".abc", ".usda", ".usdc"])
def test_export_round_trip(bpy_fresh, gt_cases, tmp_path, ext):
    from unik3d_blender.camera import export as camera_export
    made = _build(gt_cases, align="floor")
    cam = made["camera"]
    assert cam.data.type == "PERSP"
    user = bpy_fresh.data.objects.new("UserEmpty", None)
    bpy_fresh.context.scene.collection.objects.link(user)
    bpy_fresh.context.view_layer.update()
    user.select_set(True)
    path = Path(camera_export.export_camera(cam, tmp_path / f"cam{ext}"))
    assert path.is_file() and [p.name for p in tmp_path.iterdir()] == [path.name]   # no scratch left
    assert user.select_get() and not cam.select_get()                                  # selection restored
    back = _import(bpy_fresh, path)
    w, h = made["rig"]["unik3d_size"]
    assert back.data.lens == pytest.approx(cam.data.lens, rel=1e-5)
    assert _horizontal_sensor(back.data, w, h) == pytest.approx(_horizontal_sensor(cam.data, w, h), rel=1e-5)
    assert back.data.shift_x == pytest.approx(cam.data.shift_x, abs=1e-5)
    assert back.data.shift_y == pytest.approx(cam.data.shift_y, abs=1e-5)
    assert np.allclose(np.array(back.matrix_world), np.array(cam.matrix_world), atol=1e-5)
    # The align is in the file: the camera stands at its height above the floor.
    assert back.matrix_world[2][3] == pytest.approx(made["rig"]["unik3d_camera_height"], rel=1e-5)


def test_usd_carries_the_keyed_lens(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import export as camera_export
    made = _build(gt_cases)
    cam, scene = made["camera"], bpy_fresh.context.scene
    scene.frame_start, scene.frame_end = 1, 5
    lenses = {1: 20.0, 3: 28.0, 5: 35.0}
    for frame, lens in lenses.items():
        cam.data.lens = lens
        cam.data.shift_x = lens / 1000.0
        cam.data.keyframe_insert("lens", frame=frame)
        cam.data.keyframe_insert("shift_x", frame=frame)
    path = Path(camera_export.export_camera(cam, tmp_path / "cam.usd"))
    back = _import(bpy_fresh, path)
    for frame, lens in lenses.items():
        scene.frame_set(frame)
        assert back.data.lens == pytest.approx(lens, rel=1e-5)
        assert back.data.shift_x == pytest.approx(lens / 1000.0, abs=1e-6)


def _state(bpy) -> dict:
    return {"objects": sorted(o.name for o in bpy.data.objects),
            "selected": sorted(o.name for o in bpy.context.view_layer.objects if o.select_get())}


@pytest.mark.parametrize("target, message", [
    ("missing/cam.fbx", "for the camera export does not exist"),
    ("file.txt/cam.abc", "for the camera export does not exist"),
    ("cam.obj", "camera export format by extension: .fbx, .abc, .usd, .usda or .usdc (got .obj)"),
    ("folder.usd", "the camera export is a directory"),
])
def test_bad_export_target(bpy_fresh, gt_cases, tmp_path, target, message):
    from unik3d_blender.camera import export as camera_export
    from unik3d_blender.errors import AddonError
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "folder.usd").mkdir()
    made = _build(gt_cases)
    before = _state(bpy_fresh)
    with pytest.raises(AddonError) as err:
        camera_export.export_camera(made["camera"], tmp_path / target)
    assert message in str(err.value) and "\n" not in str(err.value)
    assert _state(bpy_fresh) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder.usd"]


def test_read_only_folder_is_refused(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import export as camera_export
    from unik3d_blender.errors import AddonError
    made = _build(gt_cases)
    # /proc refuses new files even for root (a chmod-ed folder does not stop root).
    with pytest.raises(AddonError, match="^/proc/unik3d_cam.fbx: the camera export cannot be written in /proc "):
        camera_export.export_camera(made["camera"], "/proc/unik3d_cam.fbx")


def test_fisheye_camera_is_refused_by_name(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import export as camera_export
    from unik3d_blender.errors import AddonError
    made = _build(gt_cases, name="room_fisheye")
    assert made["camera"].data.type == "PANO"
    with pytest.raises(AddonError, match="carry pinhole cameras only"):
        camera_export.export_camera(made["camera"], tmp_path / "cam.fbx")
    assert list(tmp_path.iterdir()) == []


def test_cli_export_camera(bpy_fresh, gt_cases, tmp_path):
    from synth.writer import write_png
    path, info = gt_cases["room_pinhole"]
    image = tmp_path / "plate.png"
    write_png(image, np.load(path)["image"])
    out, usd = tmp_path / "out.blend", tmp_path / "cam.usda"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(path),
                          "--align", "floor", "--exact-rig", "never", "--export-camera", str(usd), "-o", str(out)],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    back = _import(bpy_fresh, usd)
    assert back.matrix_world[2][3] == pytest.approx(info["pose"]["height"], rel=0.02)
    bad = subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(path),
                          "--export-camera", str(tmp_path / "nowhere" / "c.fbx"), "-o", str(tmp_path / "o2.blend")],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert "for the camera export does not exist" in bad.stderr
    assert not (tmp_path / "o2.blend").exists()


@pytest.mark.parametrize("case, extra, needle", [
    ("room_fisheye", [], "the photo's camera is FISHEYE_"),
    ("room_pinhole", ["--exact-rig", "always"], "will use the exact OSL rig"),
])
def test_cli_refuses_a_camera_the_formats_cannot_carry_before_the_build(gt_cases, tmp_path, case, extra, needle):
    """Known from the prediction (the fitted lens, the exact rig): one line, exit 2, before any
    geometry is built, nothing written."""
    from synth.writer import write_png
    path, _ = gt_cases[case]
    image = tmp_path / "plate.png"
    write_png(image, np.load(path)["image"])
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(path),
                          *extra, "--export-camera", str(tmp_path / "cam.fbx"), "-o", str(tmp_path / "r.blend")],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plate.png"]
