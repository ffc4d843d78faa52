"""Synthetic ground truth: the stored rays × distance are the rendered scene's geometry, the camera
JSON and `camera_rays` reproduce the rendered rays, the folder reads back (tiny renders)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SIZE = (48, 36)

# (name, group, lens, layout, fisheye fov in degrees)
CASES = [
    ("pinhole_room", "pinhole", None, "room", None),
    ("pinhole_street", "pinhole", None, "outdoor", None),
    ("equidistant_160", "fisheye", "FISHEYE_EQUIDISTANT", "room", 160.0),
    ("equidistant_210", "fisheye", "FISHEYE_EQUIDISTANT", "outdoor", 210.0),
    ("equisolid", "fisheye", "FISHEYE_EQUISOLID", "room", 200.0),
    ("polynomial", "fisheye", "FISHEYE_LENS_POLYNOMIAL", "room", 180.0),
    ("pano_room", "pano", None, "room", None),
    ("pano_street", "pano", None, "outdoor", None),
]


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Every case rendered once in one Blender session: {name: (arrays, info)}."""
    pytest.importorskip("bpy")
    from synth.generate import Session
    from synth import writer
    session = Session(work_dir=str(tmp_path_factory.mktemp("synth_work")))
    out = {}
    folder = tmp_path_factory.mktemp("synth_set")
    for i, (name, group, lens, layout, fov) in enumerate(CASES):
        arrays, info = session.sample(7, i, group, SIZE, lens=lens, layout=layout, fov_deg=fov)
        writer.write_sample(folder, info["id"], arrays, info)
        out[name] = (arrays, info)
    writer.write_meta(folder, {"seed": 7, "size": list(SIZE)},
                      [{"id": v[1]["id"], "group": v[1]["group"]} for v in out.values()])
    out["_folder"] = folder
    return out


def _to_world(info: dict, points_cv: np.ndarray) -> np.ndarray:
    m = np.array(info["pose"]["matrix_world"])
    return (points_cv * [1.0, -1.0, -1.0]) @ m[:3, :3].T + m[:3, 3]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


@pytest.mark.parametrize("name", ["pinhole_room", "equisolid", "pano_room"])
def test_room_surfaces_are_their_planes(rendered, name):
    """rays × distance, taken to the world, lie on each wall/floor/ceiling plane within 1 mm."""
    arrays, info = rendered[name]
    w, d, h = info["scene"]["room"]
    planes = {"floor": (2, 0.0), "ceiling": (2, h), "wall_x0": (0, -w / 2), "wall_x1": (0, w / 2),
              "wall_y0": (1, -d / 2), "wall_y1": (1, d / 2)}
    index = {o["name"]: o["index"] for o in info["scene"]["objects"]}
    points = arrays["rays"].astype(np.float64) * arrays["distance"][..., None]
    checked = 0
    for obj, (axis, value) in planes.items():
        sel = arrays["object_index"] == index[obj]
        if sel.sum() < 10:
            continue
        world = _to_world(info, points[sel])
        assert np.abs(world[:, axis] - value).max() < 1e-3, obj
        # Independently of the known plane: a least-squares plane through the points.
        centred = world - world.mean(0)
        normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
        assert np.abs(centred @ normal).max() < 1e-3, obj
        checked += 1
    assert checked >= 3


def test_depth_is_z_and_mask_marks_surfaces(rendered):
    for name, (arrays, _) in ((k, v) for k, v in rendered.items() if not k.startswith("_")):
        mask, dist, depth, rays = arrays["mask"], arrays["distance"], arrays["depth"], arrays["rays"]
        assert mask.dtype == bool and dist.dtype == np.float32
        assert np.isfinite(dist[mask]).all() and (dist[mask] > 0).all(), name
        assert np.isnan(dist[~mask]).all() and np.isnan(depth[~mask]).all(), name
        np.testing.assert_allclose(depth[mask], (rays[..., 2] * dist)[mask], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.linalg.norm(rays[mask], axis=-1), 1.0, atol=1e-5)
        assert (arrays["object_index"][mask] > 0).all() and (arrays["object_index"][~mask] == 0).all()


def test_rooms_are_closed_and_streets_have_sky(rendered):
    arrays, _ = rendered["pano_room"]
    assert arrays["mask"].all()  # every direction of a closed room hits a surface
    arrays, info = rendered["pano_street"]
    sky = ~arrays["mask"]
    assert 0.2 < sky.mean() < 0.8
    # Sky pixels still have their ray (from the world shader's AOV), and it points up-ish.
    up = _to_world(info, arrays["rays"][sky].astype(np.float64)) - np.array(info["pose"]["location"])
    assert np.isfinite(up).all() and (up[:, 2] > -0.05).all()


def test_aov_and_position_rays_agree(rendered):
    for name, (_, info) in ((k, v) for k, v in rendered.items() if not k.startswith("_")):
        assert info["ray_aov_max_deg"] < 0.01, name


def _official_rays(cam: dict, w: int, h: int) -> np.ndarray:
    """The official unprojection of the pixel-centre grid (u = 0.5..W−0.5), written out in numpy."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    p = cam["params"]
    if cam["name"] == "Pinhole":
        r = np.stack([(u - p[2]) / p[0], (v - p[3]) / p[1], np.ones_like(u)], -1)
    elif cam["name"] == "Fisheye624":
        assert not any(p[4:]), "only the distortion-free case is written"
        xr, yr = (u - p[2]) / p[0], (v - p[3]) / p[1]
        th = np.hypot(xr, yr)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(th > 1e-9, np.tan(th) / th, 1.0)
        r = np.stack([s * xr, s * yr, np.ones_like(u)], -1)
        r[th >= np.pi / 2] = np.nan
    else:
        assert cam["name"] == "Spherical"
        width, height, hfov, vfov = p[4], p[5], 2 * p[6], 2 * p[7]
        lon = (u - (width - 1) / 2) / (width - 1) * hfov
        lat = (v - (height - 1) / 2) / (height - 1) * vfov
        r = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    return r


@pytest.mark.parametrize("name,official", [("pinhole_room", "Pinhole"), ("pinhole_street", "Pinhole"),
                                           ("equidistant_160", "Fisheye624"), ("pano_room", "Spherical")])
def test_official_camera_json_reproduces_rendered_rays(rendered, name, official):
    arrays, info = rendered[name]
    cam = info["camera"]["official"]
    assert cam["name"] == official
    gt = arrays["rays"]
    h, w = gt.shape[:2]
    ours = _official_rays(cam, w, h)
    both = np.isfinite(gt[..., 0]) & np.isfinite(ours[..., 0])
    # Where the lens sees anything, the official model must too (it has no image circle).
    assert both.sum() == np.isfinite(gt[..., 0]).sum()
    assert _angle_deg(ours[both], gt[both]).max() < 0.01


def test_no_official_json_where_no_model_is_exact(rendered):
    assert rendered["equidistant_210"][1]["camera"]["official"] is None  # Fisheye624 stops at 180°
    assert rendered["equisolid"][1]["camera"]["official"] is None
    assert rendered["polynomial"][1]["camera"]["official"] is None


def test_fisheye_fov_is_as_sampled(rendered):
    for name, fov in (("equidistant_160", 160.0), ("equidistant_210", 210.0), ("equisolid", 200.0),
                      ("polynomial", 180.0)):
        arrays, info = rendered[name]
        # The widest ray is at the edge of the image circle (or of the frame, when it cuts it).
        assert info["fov"]["max_off_axis_deg"] <= fov / 2 + 1.0, name
        assert info["fov"]["max_off_axis_deg"] > fov / 2 - 8.0, name
        assert np.isnan(arrays["rays"][..., 0]).any() or name.startswith("equidistant"), name
    assert abs(rendered["pano_room"][1]["fov"]["hfov_deg"] - 360.0) < 0.5


@pytest.mark.parametrize("name", [c[0] for c in CASES])
def test_camera_rays_of_the_blender_camera_match_rendered_rays(rendered, name, bpy_fresh):
    """The rig issue's camera → rays function reproduces the stored GT rays within 0.05°."""
    from unik3d_blender.camera.rays import camera_rays
    from synth.cameras import apply_camera
    arrays, info = rendered[name]
    spec = {"blender": info["camera"]["blender"]}
    data = bpy_fresh.data.cameras.new("check")
    apply_camera(data, spec)
    gt = arrays["rays"]
    h, w = gt.shape[:2]
    if "frame" in spec["blender"]:  # square frame cropped to W×H
        fw, fh = spec["blender"]["frame"]
        ox, oy = spec["blender"]["crop"]
        rays = camera_rays(data, fw, fh)[oy:oy + h, ox:ox + w]
    else:
        rays = camera_rays(data, w, h)
    gt_ok, ours_ok = np.isfinite(gt[..., 0]), np.isfinite(rays[..., 0])
    both = gt_ok & ours_ok
    # The image-circle edge may fall either side of a pixel centre by rounding.
    assert (gt_ok != ours_ok).sum() <= max(2, 0.01 * gt_ok.size)
    assert _angle_deg(rays[both], gt[both]).max() < 0.05


def test_dataset_reader_round_trip(rendered):
    from training.dataset import SynthDataset, list_samples
    folder = rendered["_folder"]
    ds = SynthDataset(folder)
    assert len(ds) == len(CASES)
    s = ds[0]
    arrays, info = rendered["pinhole_room"]
    assert s["image"].dtype == np.uint8 and s["image"].shape == (SIZE[1], SIZE[0], 3)
    np.testing.assert_array_equal(s["image"], arrays["image"])  # our PNG writer, read by PIL
    np.testing.assert_array_equal(s["distance"], arrays["distance"])
    assert s["metric_group"] == "S.FoV" and s["camera"]["name"] == "Pinhole"
    assert len(list_samples(folder, groups=["pano"])) == 2
    pano = SynthDataset(folder, groups=["pano"])[0]
    assert pano["image"].shape == (SIZE[0] // 2, SIZE[0], 3)  # panoramas are 2:1


def test_dataset_reader_errors(tmp_path):
    from training.dataset import SynthDataset
    from model.errors import UniK3DError
    with pytest.raises(UniK3DError, match="not found"):
        SynthDataset(tmp_path / "nope")
    with pytest.raises(UniK3DError, match="no samples"):
        SynthDataset(tmp_path)
    (tmp_path / "meta.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(UniK3DError, match="not a unik3d-synth dataset"):
        SynthDataset(tmp_path)


def test_same_seed_same_sample(tmp_path, bpy_fresh):
    from synth.generate import Session
    first = Session(work_dir=str(tmp_path)).sample(3, 5, "fisheye", (32, 24))
    second = Session(work_dir=str(tmp_path)).sample(3, 5, "fisheye", (32, 24))
    assert first[1]["camera"] == second[1]["camera"] and first[1]["scene"] == second[1]["scene"]
    for key in ("rays", "distance", "object_index"):
        np.testing.assert_array_equal(first[0][key], second[0][key])
    assert np.abs(first[0]["image"].astype(int) - second[0]["image"]).max() <= 2
    other = Session(work_dir=str(tmp_path)).sample(4, 5, "fisheye", (32, 24))
    assert other[1]["camera"] != first[1]["camera"]


def test_cli_writes_a_dataset_and_rejects_bad_input(tmp_path):
    pytest.importorskip("bpy")
    out = tmp_path / "set"
    run = subprocess.run([sys.executable, "-m", "synth", "--out", str(out), "--count", "3",
                          "--seed", "1", "--size", "32x24"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    meta = json.loads((out / "meta.json").read_text())
    assert [e["group"] for e in meta["samples"]] == ["pinhole", "fisheye", "pano"]
    assert all((out / f"{e['id']}{ext}").exists() for e in meta["samples"] for ext in (".png", ".npz", ".json"))
    for args, word in ((["--size", "32"], "--size"), (["--groups", "pinhole,tele"], "--groups"),
                       (["--count", "0"], "--count")):
        bad = subprocess.run([sys.executable, "-m", "synth", "--out", str(tmp_path / "x"),
                              "--count", "1", *args], cwd=ROOT, capture_output=True, text=True)
        assert bad.returncode == 2
        lines = bad.stderr.strip().splitlines()
        assert len(lines) == 1 and word in lines[0] and "Traceback" not in bad.stderr
