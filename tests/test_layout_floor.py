"""Floor alignment on synthetic renders with known poses (pitch and roll out to ±30°, rooms and
outdoor scenes, pinhole, fisheye and panorama), built from the ground truth as a prediction
file: the floor must come out on world Z = 0 with normal +Z, the camera at its true height."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from synth.layout_scenes import CASES, render_cases, truth_up_cv, wall_prediction

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gt_cases(tmp_path_factory):
    pytest.importorskip("bpy")
    return render_cases(tmp_path_factory.mktemp("layout_gt"))


def _tilt_and_height(camera, info) -> tuple[float, float]:
    """Angle (°) between the true world up, carried through the built camera, and world +Z; and
    the camera's world height."""
    from unik3d_blender.layout.floor import CV_TO_BLENDER
    m = np.array(camera.matrix_world, np.float64)
    up_world = m[:3, :3] @ (CV_TO_BLENDER @ truth_up_cv(info))
    return math.degrees(math.acos(float(np.clip(up_world[2], -1.0, 1.0)))), float(m[2, 3])


@pytest.mark.parametrize("case", [c[0] for c in CASES])
@pytest.mark.parametrize("align", ["floor", "auto"])
def test_floor_from_ground_truth(bpy_fresh, gt_cases, case, align):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    path, info = gt_cases[case]
    made = build_from_prediction(load_prediction_file(path), case, align=align, exact_rig="never")
    rig = made["rig"]
    tilt, height = _tilt_and_height(made["camera"], info)
    truth = info["pose"]["height"]
    assert rig["unik3d_align"] == "floor", rig["unik3d_align_note"]
    assert tilt < 1.0
    assert abs(height - truth) < 0.02 * truth
    assert abs(rig["unik3d_camera_height"] - truth) < 0.02 * truth
    assert 0 < rig["unik3d_floor_share"] <= 1 and len(rig["unik3d_floor_plane"]) == 4
    # The yaw is kept: the view heads along world +Y, as the level rig's does.
    view = np.array(made["camera"].matrix_world, np.float64)[:3, :3] @ np.array([0.0, 0.0, -1.0])
    assert abs(view[0]) < 1e-6 and view[1] > 0
    # Mesh and points moved with the rig; the mesh's lowest vertices lie on Z = 0.
    for key in ("mesh", "points"):
        assert np.allclose(np.array(made[key].matrix_world), np.array(made["camera"].matrix_world), atol=1e-6)
    mesh = made["mesh"]
    co = np.empty(len(mesh.data.vertices) * 3, np.float32)
    mesh.data.vertices.foreach_get("co", co)
    mw = np.array(mesh.matrix_world, np.float64)
    z = co.reshape(-1, 3) @ mw[:3, :3].T[:, 2] + mw[2, 3]
    assert abs(np.percentile(z, 1)) < 0.02 * truth


def test_auto_falls_back_to_level_without_a_floor(bpy_fresh, tmp_path):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.layout.floor import level_matrix
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    pred = load_prediction_file(wall_prediction(tmp_path / "wall.npz"))
    made = build_from_prediction(pred, "wall", align="auto", exact_rig="never")
    rig = made["rig"]
    assert rig["unik3d_align"] == "level"
    assert rig["unik3d_align_note"].startswith("no floor found")
    assert np.allclose(np.array(rig.matrix_world), level_matrix(), atol=1e-6)
    assert "unik3d_camera_height" not in rig


def test_floor_without_a_floor_is_one_line_and_builds_nothing(bpy_fresh, tmp_path):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    pred = load_prediction_file(wall_prediction(tmp_path / "wall.npz"))
    before = {k: len(getattr(bpy_fresh.data, k)) for k in ("objects", "meshes", "cameras", "collections")}
    with pytest.raises(AddonError, match="no floor found") as err:
        build_from_prediction(pred, "wall", align="floor", exact_rig="never")
    assert "\n" not in str(err.value)
    assert {k: len(getattr(bpy_fresh.data, k)) for k in before} == before


def test_level_is_the_default_rig(bpy_fresh, gt_cases):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.layout.floor import level_matrix
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    made = build_from_prediction(load_prediction_file(gt_cases["room_pinhole"][0]), "x", exact_rig="never")
    assert made["rig"]["unik3d_align"] == "level"
    assert np.allclose(np.array(made["rig"].matrix_world), level_matrix(), atol=1e-6)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "unik3d_blender", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd, env=env)


def test_cli_from_prediction_with_floor(bpy_fresh, gt_cases, tmp_path):
    path, info = gt_cases["outdoor_fisheye"]
    image = tmp_path / "plate.png"
    from synth.writer import write_png
    write_png(image, np.load(path)["image"])
    slim = tmp_path / "slim.npz"     # only the two required keys
    with np.load(path) as data:
        np.savez(slim, rays=data["rays"], distance=data["distance"])
    out = tmp_path / "out.blend"
    res = _cli(str(image), "--from-prediction", str(slim), "--align", "auto", "--exact-rig", "never",
               "-o", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "align: floor found: camera 2.80 m above it" in res.stderr
    bpy_fresh.ops.wm.open_mainfile(filepath=str(out))
    rig = next(o for o in bpy_fresh.data.objects if o.get("unik3d_align"))
    cam = next(o for o in bpy_fresh.data.objects if o.type == "CAMERA")
    tilt, height = _tilt_and_height(cam, info)
    assert rig["unik3d_align"] == "floor" and tilt < 1.0
    assert abs(height - info["pose"]["height"]) < 0.02 * info["pose"]["height"]
    # The photo given on the command line is what the rig shows.
    assert cam.data.background_images[0].image.size[:] == (160, 120)


@pytest.mark.parametrize("keys, message", [
    ({"rays": (6, 8, 3)}, "missing the key 'distance'"),
    ({"distance": (6, 8)}, "missing the key 'rays'"),
    ({"rays": (6, 8, 3), "distance": (6, 7)}, "key 'distance' has shape (6, 7), expected 6×8"),
    ({"rays": (6, 8, 3), "distance": (6, 8), "confidence": (8, 6)}, "key 'confidence' has shape (8, 6)"),
    ({"rays": (6, 8, 2), "distance": (6, 8)}, "key 'rays' has shape (6, 8, 2), expected H×W×3"),
])
def test_cli_from_prediction_bad_keys(tmp_path, keys, message):
    arrays = {}
    for key, shape in keys.items():
        arr = np.ones(shape, np.float32)
        if key == "rays" and shape[-1] == 3:
            arr /= math.sqrt(3.0)
        arrays[key] = arr
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    image = tmp_path / "plate.png"
    from synth.writer import write_png
    write_png(image, np.zeros((6, 8, 3), np.uint8))
    out = tmp_path / "out.blend"
    res = _cli(str(image), "--from-prediction", str(bad), "-o", str(out), cwd=tmp_path)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
    assert not out.exists()


def test_prediction_file_refuses_non_unit_rays(tmp_path):
    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    path = tmp_path / "p.npz"
    np.savez(path, rays=np.full((4, 5, 3), 2.0, np.float32), distance=np.ones((4, 5), np.float32))
    with pytest.raises(AddonError, match="'rays' must hold unit vectors"):
        load_prediction_file(path)


# A street seen from the road at grazing angles (synth.layout_scenes.street_prediction: road
# between pavements a kerb higher, parked cars, buildings; ray-cast, so no model error): a 90°
# pinhole pitched up 20° sees the ground only in the lower quarter of the frame, 5 to 80 m away.
# The fit must be exact there as everywhere: an inlier band proportional to a point's distance
# (2 % of 30 m is 60 cm) took in the pavements and the car bodies and tilted the plane.
@pytest.mark.parametrize("seed, height, pitch, fov, yaw", [
    (0, 1.6, 20.0, 90.0, 8.0), (4, 1.6, 20.0, 90.0, 8.0), (1, 5.0, 20.0, 90.0, 0.0),
    (1, 8.0, 28.0, 110.0, 0.0), (0, 3.0, 10.0, 60.0, 15.0), (1, 1.2, 20.0, 110.0, 15.0)])
def test_floor_exact_on_a_grazing_street(seed, height, pitch, fov, yaw):
    from synth.layout_scenes import street_prediction
    from unik3d_blender.layout import floor
    rays, distance, up, truth = street_prediction(seed, height, hfov_deg=fov, pitch_deg=pitch, yaw_deg=yaw)
    points = rays * distance[..., None]
    with np.errstate(invalid="ignore"):
        ground = np.abs(points @ up + truth) < 0.2     # the road and the pavements
    assert floor.MIN_SUPPORT <= ground.mean() < 0.3 and not ground[: rays.shape[0] // 2].any()
    fit = floor.fit_floor(points)
    assert fit.enough()
    assert math.degrees(math.acos(min(1.0, float(fit.normal @ up)))) < 0.01
    assert abs(fit.height - truth) < 1e-4 * truth


def test_street_through_the_command_line_stands_the_rig_on_the_road(bpy_fresh, tmp_path):
    from synth.layout_scenes import street_prediction
    from synth.writer import write_png
    rays, distance, up, truth = street_prediction(0, 1.6)
    np.savez(tmp_path / "street.npz", rays=rays, distance=distance)
    write_png(tmp_path / "street.png", np.full(distance.shape + (3,), 128, np.uint8))
    out = tmp_path / "street.blend"
    res = _cli(str(tmp_path / "street.png"), "--from-prediction", str(tmp_path / "street.npz"), "--align", "floor",
               "--exact-rig", "never", "-o", str(out), cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "camera 1.60 m above it" in res.stderr
    bpy_fresh.ops.wm.open_mainfile(filepath=str(out))
    cam = next(o for o in bpy_fresh.data.objects if o.type == "CAMERA")
    m = np.array(cam.matrix_world, np.float64)
    assert abs(m[2, 3] - truth) < 1e-3
    up_world = m[:3, :3] @ (np.diag([1.0, -1.0, -1.0]) @ up)
    assert math.degrees(math.acos(min(1.0, float(up_world[2])))) < 0.01
