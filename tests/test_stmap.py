"""ST-maps between a UniK3D camera's rays and a pinhole: the convention (normalised source x in
red, y in green, bottom-left origin), the geometry (a pinhole pixel reads the plate pixel that
sees its ray), 32-bit float EXR, and the undistort → redistort round trip within 0.05 px."""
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
    names = ("room_pinhole", "room_fisheye", "outdoor_fisheye", "outdoor_pano")
    return render_cases(tmp_path_factory.mktemp("stmap_gt"), cases=[c for c in CASES if c[0] in names])


def _camera(gt_cases, name):
    from unik3d_blender.pipeline.build import build_from_prediction
    from unik3d_blender.pipeline.prediction_file import load_prediction_file
    made = build_from_prediction(load_prediction_file(gt_cases[name][0]), name, outputs=("camera",),
                                 exact_rig="never")
    return made["camera"]


def _maps(cam, folder, overscan=0.0):
    from unik3d_blender.camera import stmap_files
    from unik3d_blender.lens import stmap
    paths = stmap_files.write_stmaps(cam, folder, overscan=overscan)
    assert sorted(os.path.basename(p) for p in paths) == sorted(os.listdir(folder))
    und, red = (stmap_files.read_exr(p) for p in paths)
    return und, red, stmap.Pinhole(*cam["unik3d_stmap_pinhole"][:4], *map(int, cam["unik3d_stmap_pinhole"][4:]))


def _alpha_at(stmap_rows_bottom_first, x, y):
    from unik3d_blender.lens.stmap import _bilinear
    return _bilinear(stmap_rows_bottom_first[::-1][..., 3:4].astype(np.float64), x, y)[..., 0]


@pytest.mark.parametrize("name, overscan", [("room_fisheye", 0.0), ("outdoor_fisheye", 0.1),
                                            ("room_pinhole", 0.1)])
def test_round_trip_and_geometry(bpy_fresh, gt_cases, tmp_path, name, overscan):
    from unik3d_blender.camera import rig
    from unik3d_blender.camera.rays import camera_rays
    from unik3d_blender.lens import stmap
    cam = _camera(gt_cases, name)
    und, red, target = _maps(cam, tmp_path, overscan)
    w, h = rig.rig_resolution(cam)
    assert und.shape == (target.height, target.width, 4) and red.shape == (h, w, 4)
    if overscan:
        assert target.width == w + 2 * round(overscan * w)
    # Undistort then redistort: every mapped pinhole pixel comes back to itself.
    tu, tv = np.meshgrid(np.arange(target.width) + 0.5, np.arange(target.height) + 0.5)
    src = stmap.sample_stmap(und, tu, tv, w, h)
    back = stmap.sample_stmap(red, src[..., 0], src[..., 1], target.width, target.height)
    ok = (und[::-1][..., 3] > 0) & (_alpha_at(red, src[..., 0], src[..., 1]) > 0.999)
    assert ok.mean() > 0.4
    err = np.linalg.norm(back - np.stack([tu, tv], -1), axis=-1)[ok]
    assert err.max() < 0.05
    # Redistort then undistort, the other way round.
    pu, pv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    q = stmap.sample_stmap(red, pu, pv, target.width, target.height)
    again = stmap.sample_stmap(und, q[..., 0], q[..., 1], w, h)
    ok2 = (red[::-1][..., 3] > 0) & (_alpha_at(und, q[..., 0], q[..., 1]) > 0.999)
    assert np.percentile(np.linalg.norm(again - np.stack([pu, pv], -1), axis=-1)[ok2], 99) < 0.05
    # Geometry: the plate point a pinhole pixel reads sees the pinhole's own ray there.
    rays = camera_rays(cam.data, w, h)
    seen = stmap._bilinear(np.nan_to_num(rays.astype(np.float64)), src[..., 0], src[..., 1])
    want = np.stack([(tu - target.cx) / target.fx, (tv - target.cy) / target.fy, np.ones_like(tu)], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.sum(seen * want, -1) / np.linalg.norm(seen, axis=-1) / np.linalg.norm(want, axis=-1)
    inner = ok & (src[..., 0] > 2) & (src[..., 0] < w - 2) & (src[..., 1] > 2) & (src[..., 1] < h - 2)
    assert np.degrees(np.arccos(np.clip(cos[inner], -1, 1))).max() < 0.05


def test_pinhole_plate_gives_the_identity_in_the_st_convention(bpy_fresh, gt_cases, tmp_path):
    cam = _camera(gt_cases, "room_pinhole")
    und, red, target = _maps(cam, tmp_path)
    h, w = und.shape[:2]
    # File row 0 is the bottom row: green there is (0.5)/H; red of column i is (i + 0.5)/W.
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    assert np.allclose(und[..., 0], (cols + 0.5) / w, atol=2e-5)
    assert np.allclose(und[..., 1], (rows + 0.5) / h, atol=2e-5)
    assert np.allclose(red[..., :2], und[..., :2], atol=2e-5)
    assert (und[..., 3] == 1).all()


def test_stmaps_are_32_bit_float_exr(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import stmap_files
    cam = _camera(gt_cases, "room_fisheye")
    paths = stmap_files.write_stmaps(cam, tmp_path)
    for path in paths:
        head = Path(path).read_bytes()[:2000]
        assert head[:4] == b"\x76\x2f\x31\x01"                       # OpenEXR magic
        channels = head[head.index(b"channels\x00chlist\x00") + 20:]   # name, type, int32 size
        # Each channel record: name\0, pixel type (int32: 2 = FLOAT, 1 = HALF), ...
        types = []
        for _ in range(4):
            name_end = channels.index(b"\x00")
            types.append(int.from_bytes(channels[name_end + 1:name_end + 5], "little"))
            channels = channels[name_end + 17:]
        assert types == [2, 2, 2, 2], types


def test_panorama_is_refused_and_nothing_written(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import stmap_files
    from unik3d_blender.errors import AddonError
    cam = _camera(gt_cases, "outdoor_pano")
    with pytest.raises(AddonError, match="is a panorama .*no pinhole can show it, no ST-maps written"):
        stmap_files.write_stmaps(cam, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_missing_folder_is_one_line(bpy_fresh, gt_cases, tmp_path):
    from unik3d_blender.camera import stmap_files
    from unik3d_blender.errors import AddonError
    cam = _camera(gt_cases, "room_pinhole")
    with pytest.raises(AddonError, match="the ST-map folder does not exist"):
        stmap_files.write_stmaps(cam, tmp_path / "nope")


@pytest.mark.parametrize("folder", ["/proc", "/sys/kernel"])
def test_a_folder_that_takes_no_files_is_refused_before_any_map(bpy_fresh, gt_cases, folder):
    """Root passes every permission check, so the refusal must come from a real write attempt;
    the Undistort/Redistort buttons call the same check before computing any map."""
    from unik3d_blender.camera import stmap_files
    from unik3d_blender.errors import AddonError
    if not os.path.isdir(folder):
        pytest.skip(f"no {folder} here")
    cam = _camera(gt_cases, "room_pinhole")
    images = len(bpy_fresh.data.images)
    with pytest.raises(AddonError, match=f"^{folder}: the ST-map folder cannot be written in {folder} "):
        stmap_files.write_stmaps(cam, folder)
    assert len(bpy_fresh.data.images) == images


def test_cli_stmap(gt_cases, tmp_path):
    from synth.writer import write_png
    path, _ = gt_cases["room_fisheye"]
    image = tmp_path / "plate.png"
    write_png(image, np.load(path)["image"])
    maps = tmp_path / "maps"
    maps.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-m", "unik3d_blender", str(image), "--from-prediction", str(path),
                          "--exact-rig", "never", "--stmap", str(maps), "-o", str(tmp_path / "o.blend")],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    assert sorted(os.listdir(maps)) == ["plate_Camera_redistort.exr", "plate_Camera_undistort.exr"]
    assert "ST-maps written" in res.stderr
    # The maps are written before the .blend is saved, so the file says which pinhole they
    # undistort to: the camera's unik3d_stmap_pinhole (fx, fy, cx, cy, width, height).
    import bpy

    from unik3d_blender.camera.stmap_files import read_exr
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "o.blend"))
    cam = bpy.data.objects["plate Camera"]
    fx, fy, cx, cy, w, h = cam["unik3d_stmap_pinhole"]
    assert fx > 0 and fy > 0 and (w, h) == (160, 120) and 0 < cx < w and 0 < cy < h
    assert read_exr(str(maps / "plate_Camera_undistort.exr")).shape[:2] == (h, w)
