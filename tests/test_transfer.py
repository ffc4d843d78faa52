"""The worker sends only the pixels a build reads (pipeline/transfer.py, `sample` in model/runner.py),
and the build from them is the build from the full-size file, value for value: mesh, cloud,
colours, confidence, camera fit, clipping, exact rig, ray fan and floor, for a pinhole, a fisheye
and a panorama, and for a real worker run on the fixture network."""
from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from model import runner  # noqa: E402  (numpy only: the worker's own sampler)
from unik3d_blender import compat  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.lens import ray_grid  # noqa: E402
from unik3d_blender.pipeline import reconstruct, transfer  # noqa: E402
from unik3d_blender.pipeline.options import ReconstructOptions  # noqa: E402
from unik3d_blender.prediction import Prediction, SampledPrediction  # noqa: E402

EXACT = "ALWAYS" if compat.HAS_CUSTOM_CAMERA else "NEVER"


def net_field(kind: str, hn: int, wn: int) -> np.ndarray:
    """Network-grid rays of a lens: a pinhole, a 200° equidistant fisheye with a wobble no
    Blender lens follows, or a 360° × 180° panorama."""
    u, v = np.meshgrid((np.arange(wn) + 0.5) / wn, (np.arange(hn) + 0.5) / hn)
    if kind == "pinhole":
        rays = np.stack([(u - 0.5) * 1.4, (v - 0.5) * 1.4 * hn / wn, np.ones_like(u)], -1)
    elif kind == "fisheye":
        x, y = (u - 0.5) * 2.0, (v - 0.5) * 2.0 * hn / wn
        r = np.hypot(x, y)
        theta = r * math.radians(100.0) * (1.0 + 0.05 * x)
        phi = np.arctan2(y, x)
        rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    else:
        lon, lat = (u - 0.5) * 2 * np.pi, (v - 0.5) * np.pi
        rays = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    return (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).astype(np.float32)


def room_distance(rays: np.ndarray) -> np.ndarray:
    """Distance along each ray to the inside of a box room: floor 1.5 m below the camera (OpenCV
    y down), ceiling 1.2 m above, walls at x = ±3.5 m and z = −4, +5 m."""
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = [np.where(rays[..., 1] > 0, 1.5 / rays[..., 1], np.inf),
                np.where(rays[..., 1] < 0, -1.2 / rays[..., 1], np.inf),
                np.where(rays[..., 0] > 0, 3.5 / rays[..., 0], np.inf),
                np.where(rays[..., 0] < 0, -3.5 / rays[..., 0], np.inf),
                np.where(rays[..., 2] > 0, 5.0 / rays[..., 2], np.inf),
                np.where(rays[..., 2] < 0, -4.0 / rays[..., 2], np.inf)]
    return np.min(hits, axis=0).astype(np.float32)


def predicted(kind: str, h: int, w: int, pads=(0, 0, 0, 0), seed: int = 0) -> dict[str, np.ndarray]:
    """What the predictor returns for a photo of h × w: full-size rays resized from the network
    map (about 1/10 of the padded size) as the official code resizes them, distances to a room,
    noisy confidence, a photo."""
    hp, wp = ray_grid.padded_size(h, w, pads)
    hn, wn = max(2, round(hp / 10)), max(2, round(wp / 10))
    net = net_field(kind, hn, wn)
    rays = ray_grid.upsample_rays(net, pads, h, w)
    rng = np.random.default_rng(seed)
    distance = room_distance(rays) * (1.0 + 0.002 * rng.standard_normal((h, w))).astype(np.float32)
    points = (rays * distance[..., None]).astype(np.float32)
    return {"points": points, "rays": rays, "depth": points[..., 2].copy(), "distance": distance,
            "confidence": (0.1 + 0.05 * rng.random((h, w))).astype(np.float32),
            "intrinsics": np.array([1.2, 0.9, wn / 2, hn / 2], np.float32),
            "sh_coeffs": np.zeros((15, 3), np.float32),
            "image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            "net_hw": np.array([hn, wn]), "net_rays": net, "paddings": np.array(pads, np.int64)}


def sampled(arrays: dict, options: ReconstructOptions, folder, image=True):
    """The prediction as the job gets it: the plan, the worker's sampler, its file, read back."""
    h, w = arrays["distance"].shape
    req = transfer.sample_request(h, w, options, str(folder / "sample.npz"), have_image=image,
                                  valid=runner.every_pixel_valid(arrays))
    runner.write_outputs(runner.sample_arrays(arrays, req["grids"], req["full"], req["median"]),
                         folder / "sample.npz")
    return transfer.load_sample(req["out"], req, image=arrays["image"] if image else None), req


def plain(value):
    """Blender's vectors, matrices and sets as nested tuples (copies: they outlive the file)."""
    if isinstance(value, (str, bytes)):
        return value
    if isinstance(value, set):
        return tuple(sorted(value))
    if hasattr(value, "__len__"):
        return tuple(plain(v) for v in value)
    return value


def rna_values(idb) -> dict:
    """Every plain RNA property and custom property of a datablock."""
    out = {}
    for prop in idb.bl_rna.properties:
        if prop.type in {"BOOLEAN", "INT", "FLOAT", "STRING", "ENUM"} and \
                prop.identifier not in {"session_uid", "use_nodes", "custom_bytecode", "custom_bytecode_hash"}:
            out[prop.identifier] = plain(getattr(idb, prop.identifier))
    for key in idb.keys():
        value = idb[key]
        if key == "unik3d_parametric":   # the fit, less how long it took
            value = {k: v for k, v in json.loads(value).items() if k != "seconds"}
        out[f"[{key}]"] = value.to_list() if hasattr(value, "to_list") else value
    return out


def attributes(data) -> dict:
    out = {}
    for attr in data.attributes:
        if attr.name.startswith(".select"):
            continue
        prop = {"FLOAT_VECTOR": "vector", "FLOAT2": "vector", "FLOAT_COLOR": "color",
                "INT32_2D": "value"}.get(attr.data_type, "value")
        width = {"FLOAT_VECTOR": 3, "FLOAT2": 2, "FLOAT_COLOR": 4, "INT32_2D": 2}.get(attr.data_type, 1)
        dtype = np.int32 if attr.data_type.startswith("INT") else (bool if attr.data_type == "BOOLEAN" else np.float32)
        values = np.empty(len(attr.data) * width, dtype)
        attr.data.foreach_get(prop, values)
        out[f"{attr.domain}:{attr.name}"] = values
    return out


def snapshot(made) -> dict:
    """What a user gets, as plain values: every object's transform, data attributes and
    properties, and the exact rig's ray map pixels."""
    out = {"align": (made.align, made.align_note)}
    for role, idb in made.items():
        if isinstance(idb, bpy.types.Object):
            out[f"{role} matrix"] = np.array(idb.matrix_world)
            out[f"{role} object"] = rna_values(idb)
            if idb.data is not None:
                out[f"{role} data"] = rna_values(idb.data)
                if hasattr(idb.data, "attributes"):
                    out[f"{role} attributes"] = attributes(idb.data)
        elif isinstance(idb, bpy.types.Material):
            out[role] = rna_values(idb)
    cam = made.get("camera")
    if cam is not None and cam.data.get("unik3d_ray_map_image"):
        img = bpy.data.images[cam.data["unik3d_ray_map_image"]]
        px = np.empty(len(img.pixels), np.float32)
        img.pixels.foreach_get(px)
        out["ray map"] = px
    return out


def assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], dict) and not key.endswith("attributes"):
            assert a[key] == b[key], key
        elif isinstance(a[key], dict):
            assert a[key].keys() == b[key].keys(), key
            for name in a[key]:
                np.testing.assert_array_equal(a[key][name], b[key][name], err_msg=f"{key} {name}")
        elif isinstance(a[key], np.ndarray):
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        else:
            assert a[key] == b[key], key


def build(pred, options, name="photo") -> dict:
    bpy.ops.wm.read_homefile(use_empty=True)
    return snapshot(reconstruct.build_from_prediction(pred, name, options=options))


@pytest.mark.parametrize("kind,hw,pads,steps,align", [
    ("pinhole", (300, 400), (0, 0, 0, 0), (3, 2), "auto"),     # > EVAL_PIXELS: the fit's sub-grids
    ("fisheye", (240, 300), (0, 0, 12, 12), (4, 3), "level"),  # padded network map
    ("panorama", (160, 320), (0, 0, 0, 0), (1, 1), "floor"),   # step 1: the grids are every pixel
])
def test_the_build_from_the_samples_is_the_build_from_the_full_file(tmp_path, kind, hw, pads, steps, align):
    arrays = predicted(kind, *hw, pads)
    options = ReconstructOptions(outputs=("mesh", "points", "camera", "rays"), mesh_step=steps[0],
                                 points_step=steps[1], exact_rig=EXACT, ray_map_dir=str(tmp_path),
                                 align=align)
    pred, req = sampled(arrays, options, tmp_path)
    assert isinstance(pred, SampledPrediction)
    full = Prediction(**{k: arrays[k] for k in ("points", "rays", "distance", "depth", "confidence",
                                                  "image", "intrinsics", "sh_coeffs", "net_rays", "paddings")})
    want, got = build(full, options), build(pred, options)
    assert_same(want, got)
    assert want["camera object"]["[unik3d_exact_rig]"] == (EXACT == "ALWAYS")
    assert "rays attributes" in want and want["align"][0] == ("level" if align == "level" else "floor")


def test_what_travels_grows_with_the_objects_not_with_the_photo(tmp_path):
    """The same grids from a photo four times larger cost the same bytes; the default density
    builds the same objects from the samples as from the full file."""
    sizes = []
    for scale in (1, 2):
        arrays = predicted("pinhole", 400 * scale, 600 * scale, seed=3)
        options = ReconstructOptions(exact_rig=EXACT, ray_map_dir=str(tmp_path),
                                     mesh_step=3 * scale, points_step=2 * scale)
        pred, req = sampled(arrays, options, tmp_path, image=False)
        assert req["full"] == ["image"] and not req["median"]   # no ray fan: no median
        sizes.append(os.path.getsize(tmp_path / "sample.npz") - arrays["image"].nbytes)
    assert sizes[1] < 1.1 * sizes[0], sizes
    per_pixel = sum(arrays[k].nbytes for k in runner.PIXEL_KEYS)
    assert sizes[1] < per_pixel / 4, (sizes, per_pixel)
    options = ReconstructOptions(exact_rig=EXACT, ray_map_dir=str(tmp_path))   # the default steps
    pred, _ = sampled(arrays, options, tmp_path)
    assert_same(build(Prediction(**{k: v for k, v in arrays.items() if k != "net_hw"}), options),
                build(pred, options))


def test_a_prediction_with_invalid_pixels_travels_whole(tmp_path):
    arrays = predicted("pinhole", 60, 80)
    arrays["points"][10, 20] = np.nan
    arrays["distance"][10, 20] = np.nan
    options = ReconstructOptions(exact_rig=EXACT, ray_map_dir=str(tmp_path), mesh_step=2)
    pred, req = sampled(arrays, options, tmp_path)
    assert not runner.every_pixel_valid(arrays) and req["grids"] == []
    assert isinstance(pred, Prediction) and np.isnan(pred.points[10, 20]).all()
    np.testing.assert_array_equal(pred.rays, arrays["rays"])


@pytest.mark.parametrize("field,value", [("rays", 0.0), ("rays", np.inf), ("distance", 0.0),
                                         ("distance", -1.0), ("points", np.nan)])
def test_one_invalid_pixel_is_enough_to_send_everything(field, value):
    arrays = predicted("pinhole", 30, 40)
    assert runner.every_pixel_valid(arrays)
    arrays[field][7, 9] = value
    assert not runner.every_pixel_valid(arrays)


def test_values_the_worker_did_not_send_are_an_error_naming_them(tmp_path):
    arrays = predicted("pinhole", 60, 80)
    pred, _ = sampled(arrays, ReconstructOptions(outputs=("points",), points_step=3), tmp_path)
    with pytest.raises(AddonError, match="rays at a 30×40 grid of pixels was not sent"):
        pred.values("rays", np.arange(0, 60, 2), np.arange(0, 80, 2))
    with pytest.raises(AddonError, match="full-size points was not sent"):
        pred.full("points")
    with pytest.raises(AddonError, match="median distance was not sent"):
        pred.distance_median()


@pytest.mark.parametrize("grids,words", [
    ("x", "must be a list"), ([{"rows": [0], "cols": [99], "keys": ["rays"]}], "cols must lie in 0..39"),
    ([{"rows": [0.5], "cols": [1], "keys": ["rays"]}], "whole numbers"),
    ([{"rows": [0], "cols": [1], "keys": ["normals"]}], "keys must be a list of"),
])
def test_bad_sample_grids_are_one_line(grids, words):
    with pytest.raises(runner.UniK3DError, match=words):
        runner.sample_arrays(predicted("pinhole", 30, 40), grids)


def test_a_real_worker_run_builds_what_its_full_file_builds(tmp_path, fixture_checkpoint):
    """Fixture network, the real worker process: the job builds from the samples it asked for,
    and `keep_prediction` still writes the full-size file, whose build is the same."""
    pytest.importorskip("torch")
    from PIL import Image

    from unik3d_blender.worker import client as worker_client
    photo = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(4).integers(0, 256, (72, 96, 3), dtype=np.uint8)).save(photo)
    kept = tmp_path / "kept.npz"
    options = ReconstructOptions(weights=str(fixture_checkpoint("vits")), resolution_level=0,
                                 python=sys.executable, outputs=("mesh", "points", "camera", "rays"),
                                 mesh_step=2, points_step=3, exact_rig=EXACT, ray_map_dir=str(tmp_path),
                                 keep_prediction=str(kept))
    try:
        bpy.ops.wm.read_homefile(use_empty=True)
        job = reconstruct.ReconstructJob(str(photo), options=options)
        got = snapshot(job.run())
        assert [r.get("cmd") for r in (job.request, job.sample_request)] == ["predict", "sample"]
        assert job.predict_reply["held"] and job.predict_reply["size"] == [96, 72]
        assert job.predict_reply["valid"] and job.sample_request["grids"]
    finally:
        worker_client.shutdown_all()
    assert kept.is_file()
    full = Prediction.load(kept)
    assert full.points.shape == (72, 96, 3)
    want = build(full, ReconstructOptions.make(options, keep_prediction=None))
    # Provenance is the job's own (weights, timings): the geometry, camera and rig are compared.
    for snap in (want, got):
        for key in [k for k in snap["rig object"] if k.startswith("[unik3d_") and k != "[unik3d_size]"]:
            del snap["rig object"][key]
    assert_same(want, got)
    assert got["camera data"]["[unik3d_parametric]"]["resolution"] == [96, 72]


def test_the_workers_npz_writer_writes_what_numpy_and_the_addon_read(tmp_path):
    from unik3d_blender.prediction import read_npz
    arrays = {"grid": np.arange(24, dtype=np.float32).reshape(2, 4, 3), "image": np.zeros((2, 3, 3), np.uint8),
              "scalar": np.array(3.5), "fortran": np.asfortranarray(np.ones((3, 2))), "empty": np.zeros((0, 3)),
              "view": np.arange(24).reshape(2, 3, 4)[:, ::2]}
    runner.save_npz(tmp_path / "a.npz", arrays)
    ours = read_npz(str(tmp_path / "a.npz"))
    with np.load(tmp_path / "a.npz") as theirs:
        for key, value in arrays.items():
            for got in (theirs[key], ours[key]):
                assert got.dtype == value.dtype and got.shape == value.shape, key
                np.testing.assert_array_equal(got, value)
    with pytest.raises(runner.UniK3DError, match="objects"):
        runner.save_npz(tmp_path / "b.npz", {"o": np.array([object()])})


def test_a_real_worker_run_with_passes_writes_every_pixel_of_the_plate(tmp_path):
    """The passes are the whole plate: a photo run that asks for them gets the full prediction
    from the worker (not the sampled pixels) and writes the EXR at the photo's size, with the
    prediction's own distances (the bundled demo model: its rays make a camera)."""
    pytest.importorskip("torch")
    OpenEXR = pytest.importorskip("OpenEXR")
    from PIL import Image

    from unik3d_blender.worker import client as worker_client
    photo = tmp_path / "photo.png"
    Image.open(Path(__file__).resolve().parents[1] / "samples" / "room.jpg").resize((96, 72)).save(photo)
    kept, passes = tmp_path / "kept.npz", tmp_path / "passes.exr"
    options = ReconstructOptions(resolution_level=0, python=sys.executable, exact_rig=EXACT,
                                 ray_map_dir=str(tmp_path), keep_prediction=str(kept), passes=str(passes))
    try:
        bpy.ops.wm.read_homefile(use_empty=True)
        job = reconstruct.ReconstructJob(str(photo), options=options)
        job.run()
        assert job.request["hold"] is False and job.sample_request is None
    finally:
        worker_client.shutdown_all()
    channels = OpenEXR.File(str(passes), separate_channels=True).channels()
    distance = np.asarray(channels["distance"].pixels, np.float64)
    assert distance.shape == (72, 96)
    truth = Prediction.load(kept).distance
    np.testing.assert_allclose(distance, truth, rtol=1e-6)
