"""reconstruct_image / build_from_prediction: new collections every run, existing data untouched,
bad input rejected before the scene is touched, a half-built result removed again, and the
worker round trip (through the fake worker of tests/fake_worker) for files, datablocks and
cameras, blocking and non-blocking."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from unik3d_blender.geometry import points  # noqa: E402
from unik3d_blender.pipeline import reconstruct  # noqa: E402
from unik3d_blender.worker import client as worker_client  # noqa: E402
from unik3d_blender.pipeline.prebuild import prebuild  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.prediction import Prediction  # noqa: E402

FAKE_ROOT = Path(__file__).resolve().parent / "fake_worker"
H, W = 12, 16


class FixedFit:
    kind, residual_deg = "PERSP", 0.0

    def apply(self, camera_data, scene=None):
        camera_data.lens = 35.0


def small_prediction() -> Prediction:
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - W / 2) / 20, (v - H / 2) / 20, np.ones_like(u)], -1)
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = np.arange(W) * 15
    return Prediction.from_rays(rays, 2.0 + 0.1 * u, image=img)


def snapshot() -> dict:
    """Everything a reconstruction could touch, by name, plus the scene settings it changes."""
    data = {attr: sorted(i.name for i in getattr(bpy.data, attr))
            for attr in ("objects", "meshes", "pointclouds", "cameras", "materials", "images",
                         "node_groups", "collections", "scenes", "worlds")}
    s = bpy.context.scene
    data["scene"] = (s.camera.name if s.camera else None, s.render.resolution_x, s.render.resolution_y,
                     s.render.resolution_percentage, sorted(c.name for c in s.collection.children),
                     sorted(o.name for o in s.collection.objects))
    return data


@pytest.fixture
def user_scene(bpy_fresh):
    """A file with the user's own things in it: a cube, a camera set as scene camera."""
    mesh = bpy.data.meshes.new("Cube")
    mesh.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [], [(0, 1, 2)])
    cube = bpy.data.objects.new("Cube", mesh)
    bpy.context.scene.collection.objects.link(cube)
    cam = bpy.data.objects.new("UserCam", bpy.data.cameras.new("UserCam"))
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    bpy.context.scene.render.resolution_x, bpy.context.scene.render.resolution_y = 1234, 567
    return bpy


@pytest.fixture
def fake_worker(monkeypatch, tmp_path):
    """Point the add-on at the fake worker; returns the path of its request log."""
    monkeypatch.setattr(worker_client, "PROJECT_ROOT", FAKE_ROOT)
    log = tmp_path / "requests.jsonl"
    monkeypatch.setenv("FAKE_LOG", str(log))
    monkeypatch.setattr("unik3d_blender.lens.camera_fit.fit_camera", lambda rays, kind="AUTO", **kw: FixedFit())
    yield log
    worker_client.shutdown_all()


def requests(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def test_each_run_makes_a_new_collection_and_leaves_existing_data_alone(user_scene):
    cube_before = [tuple(v.co) for v in bpy.data.objects["Cube"].data.vertices]
    first = reconstruct.build_from_prediction(small_prediction(), "room", fit=FixedFit())
    second = reconstruct.build_from_prediction(small_prediction(), "room", fit=FixedFit())
    assert first["collection"].name == "room" and second["collection"].name != "room"
    assert second["collection"].name.startswith("room")
    assert set(first["collection"].objects.keys()).isdisjoint(second["collection"].objects.keys())
    assert len(first["collection"].objects) == 4 and len(second["collection"].objects) == 4
    assert [tuple(v.co) for v in bpy.data.objects["Cube"].data.vertices] == cube_before
    assert bpy.context.scene.camera.name == "UserCam"   # the user's camera stays the scene camera
    assert "Cube" in bpy.context.scene.collection.objects


@pytest.mark.parametrize("bad", [
    dict(outputs=("mesh", "voxels")),
    dict(outputs=()),
    dict(mesh_step=0),
    dict(mesh_step=1.5),
    dict(max_stretch=-1.0),
    dict(name=""),
    dict(pred="all-nan"),
    dict(image="not an image"),
])
def test_bad_build_arguments_leave_the_scene_exactly_as_it_was(user_scene, bad):
    before = snapshot()
    pred = small_prediction()
    if bad.pop("pred", None):
        pred = Prediction.from_rays(pred.rays, np.full((H, W), np.nan))
    name = bad.pop("name", "room")
    with pytest.raises(AddonError):
        reconstruct.build_from_prediction(pred, name, fit=FixedFit(), **bad)
    assert snapshot() == before


def test_a_failure_halfway_removes_what_was_built(user_scene, monkeypatch):
    before = snapshot()

    def broken(*args, **kwargs):
        kwargs["created"].append(bpy.data.meshes.new("half-made"))
        raise RuntimeError("out of memory while building points")

    monkeypatch.setattr(points, "build_points_object", broken)
    with pytest.raises(RuntimeError, match="out of memory"):
        reconstruct.build_from_prediction(small_prediction(), "room", fit=FixedFit())
    assert snapshot() == before


@pytest.mark.parametrize("case", ["missing", "directory", "empty", "camera-json", "camera-params",
                                  "camera-object", "weights", "level", "level-text", "outputs"])
def test_bad_reconstruct_input_is_refused_before_touching_anything(user_scene, fake_worker, tmp_path, case):
    image = tmp_path / "photo.png"
    image.write_bytes(b"\x89PNG\r\n\x1a\n")
    kwargs = {}
    if case == "missing":
        image = tmp_path / "nope.png"
    elif case == "directory":
        image = tmp_path
    elif case == "empty":
        image = tmp_path / "empty.png"
        image.write_bytes(b"")
    elif case == "camera-json":
        (tmp_path / "cam.json").write_text("{not json")
        kwargs["camera"] = str(tmp_path / "cam.json")
    elif case == "camera-params":
        kwargs["camera"] = {"name": "Pinhole", "params": [500, "x", 320, 240]}
    elif case == "camera-object":
        kwargs["camera"] = bpy.data.objects["Cube"]
    elif case == "weights":
        kwargs["weights"] = str(tmp_path / "missing.safetensors")
    elif case == "level":
        kwargs["resolution_level"] = 12
    elif case == "level-text":
        kwargs["resolution_level"] = "high"
    elif case == "outputs":
        kwargs["outputs"] = "mesh,cloud"
    before = snapshot()
    with pytest.raises(AddonError) as info:
        reconstruct.reconstruct_image(str(image), **kwargs)
    assert "\n" not in str(info.value)
    assert snapshot() == before
    assert requests(fake_worker) == []     # not even a worker was started


def test_worker_errors_leave_the_scene_untouched(user_scene, fake_worker, tmp_path):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"garbage")
    before = snapshot()
    with pytest.raises(AddonError, match="cannot identify image file"):
        reconstruct.reconstruct_image(str(bad))
    crash = tmp_path / "crash.png"
    crash.write_bytes(b"garbage")
    with pytest.raises(AddonError, match="Segmentation fault"):
        reconstruct.reconstruct_image(str(crash))
    assert snapshot() == before
    # and the next run works, with a fresh worker
    good = tmp_path / "good.png"
    good.write_bytes(b"anything: the fake worker makes up an 8x6 image")
    made = reconstruct.reconstruct_image(str(good))
    assert made["collection"].name == "good"
    hellos = [r for r in requests(fake_worker) if r["cmd"] == "hello"]
    assert len(hellos) == 2


def test_reconstruct_file_through_the_worker(user_scene, fake_worker, tmp_path):
    photo = tmp_path / "kitchen.jpg"
    photo.write_bytes(b"jpeg-ish")
    stages = []
    made = reconstruct.reconstruct_image(str(photo), resolution_level=3, weights=None,
                                         progress=lambda s, f: stages.append((s, f)))
    assert made["collection"].name == "kitchen"
    assert {"rig", "camera", "mesh", "points", "image"} <= set(made)
    assert len(made["mesh"].data.vertices) == 48 and len(made["points"].data.points) == 48
    req = [r for r in requests(fake_worker) if r["cmd"] == "predict"][0]
    assert req["image"] == str(photo) and req["resolution_level"] == 3
    assert req["camera"] is None and req["rays"] is None
    assert ("network", 0.5) in stages and stages[-1] == ("build", 1.0)
    assert made["rig"]["unik3d_arch"] == "vits"
    assert req["hold"] and req["out"] is None        # no full-size file unless it is kept
    assert not os.path.exists(os.path.dirname(req["decoded"]))   # temp files cleaned up
    # a second run reuses the worker and the loaded weights
    reconstruct.reconstruct_image(str(photo))
    cmds = [r["cmd"] for r in requests(fake_worker)]
    assert cmds == ["hello", "load", "predict", "sample", "predict", "sample"]


def test_packed_datablock_is_sent_as_pixels_in_the_right_orientation(user_scene, fake_worker):
    img = bpy.data.images.new("Painted", 8, 5, alpha=True)
    px = np.zeros((5, 8, 4), np.float32)
    px[..., 3] = 1.0
    px[4, 0, :3] = (1.0, 0.0, 0.0)       # Blender row 4 = top of the picture: top-left red
    img.pixels.foreach_set(px.ravel())
    img.pack()
    made = reconstruct.reconstruct_image(img)
    req = [r for r in requests(fake_worker) if r["cmd"] == "predict"][0]
    assert req["image"].endswith(".npy")
    assert made["image"] == img                         # the user's datablock is reused, not copied
    assert made["collection"].name == "Painted"
    cloud = made["points"].data
    col = np.empty(len(cloud.points) * 4, np.float32)
    cloud.attributes["Color"].data.foreach_get("color", col)
    pos = np.empty(len(cloud.points) * 3, np.float32)
    cloud.attributes["position"].data.foreach_get("vector", pos)
    col, pos = col.reshape(-1, 4), pos.reshape(-1, 3)
    red = np.flatnonzero(col[:, 0] > 0.5)
    assert len(red) == 1
    p = pos[red[0]]
    assert p[0] < 0 and p[1] > 0        # camera-local: left (−x) and up (+y)


def test_camera_object_conditions_with_its_rays_and_json_camera_is_passed_on(user_scene, fake_worker, tmp_path):
    img = bpy.data.images.new("Shot", 16, 12)
    img.pack()
    cam = bpy.data.objects["UserCam"]
    cam.data.lens = 24.0
    reconstruct.reconstruct_image(img, camera=cam)
    cam_json = tmp_path / "cam.json"
    cam_json.write_text(json.dumps({"name": "Pinhole", "params": [20, 20, 8, 6]}))
    reconstruct.reconstruct_image(img, camera=str(cam_json))
    reqs = [r for r in requests(fake_worker) if r["cmd"] == "predict"]
    assert reqs[0]["rays"] is not None and reqs[1]["camera"] == {"name": "Pinhole", "params": [20.0, 20.0, 8.0, 6.0]}


def test_camera_rays_sent_match_the_blender_camera(user_scene, fake_worker, monkeypatch):
    from unik3d_blender.camera.rays import camera_rays
    sent = {}
    real_save = np.save

    def spy(path, arr, *a, **k):
        if str(path).endswith("rays.npy"):
            sent["rays"] = np.array(arr)
        return real_save(path, arr, *a, **k)

    monkeypatch.setattr(np, "save", spy)
    img = bpy.data.images.new("Shot", 16, 12)
    img.pack()
    cam = bpy.data.objects["UserCam"]
    cam.data.lens = 24.0
    made = reconstruct.reconstruct_image(img, camera=cam)
    np.testing.assert_allclose(sent["rays"], camera_rays(cam.data, 16, 12), atol=1e-6)
    # the fake worker passes given rays through: the built points lie on them
    cloud = made["points"].data
    pos = np.empty(len(cloud.points) * 3, np.float32)
    cloud.attributes["position"].data.foreach_get("vector", pos)
    dirs = pos.reshape(-1, 3) / np.linalg.norm(pos.reshape(-1, 3), axis=1, keepdims=True)
    want = sent["rays"].reshape(-1, 3) * [1, -1, -1]
    assert np.max(np.min(np.linalg.norm(dirs[:, None] - want[None], axis=-1), axis=1)) < 1e-5


def test_non_blocking_job_polls_to_completion(user_scene, fake_worker, tmp_path):
    photo = tmp_path / "porch.png"
    photo.write_bytes(b"x")
    job = reconstruct.ReconstructJob(str(photo))
    before = snapshot()
    job.start()
    assert snapshot() == before          # nothing built until finish()
    deadline = time.time() + 30
    while job.poll() not in ("ready", "failed") and time.time() < deadline:
        time.sleep(0.01)
    assert job.state == "ready", job.error
    made = job.finish()
    assert made["collection"].name == "porch" and job.state == "done"


def test_cancel_kills_the_worker_and_builds_nothing(user_scene, fake_worker, tmp_path):
    slow = tmp_path / "slow.png"
    slow.write_bytes(b"x")
    before = snapshot()
    job = reconstruct.ReconstructJob(str(slow))
    job.start()
    proc = job.worker.proc
    t = time.time()
    # Until the worker has decoded the image and the head start is built (prebuild.py) …
    while job.prebuilt is None and time.time() - t < 10:
        job.poll()
        time.sleep(0.01)
    assert job.state == "predicting" and job.prebuilt is not None
    job.cancel()   # … which the cancel removes with the rest
    assert proc.wait(timeout=5) is not None and job.state == "cancelled"
    assert snapshot() == before
    with pytest.raises(AddonError, match="not ready"):
        job.finish()
    # the next run starts a fresh worker and works
    good = tmp_path / "good.png"
    good.write_bytes(b"x")
    assert reconstruct.reconstruct_image(str(good))["collection"].name == "good"


def test_prediction_npz_round_trip_and_bad_files(tmp_path):
    pred = small_prediction()
    pred.save(tmp_path / "p.npz")
    back = Prediction.load(tmp_path / "p.npz")
    np.testing.assert_array_equal(back.points, pred.points)
    np.testing.assert_array_equal(back.image, pred.image)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(AddonError, match="not a readable prediction"):
        Prediction.load(tmp_path / "bad.npz")
    np.savez(tmp_path / "partial.npz", points=pred.points)
    with pytest.raises(AddonError, match="missing rays, distance"):
        Prediction.load(tmp_path / "partial.npz")
    with pytest.raises(AddonError, match="not found"):
        Prediction.load(tmp_path / "none.npz")


def test_saved_file_keeps_the_packed_photo(bpy_fresh, tmp_path):
    reconstruct.build_from_prediction(small_prediction(), "room", fit=FixedFit())
    path = str(tmp_path / "r.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    img = bpy.data.images["room"]
    assert img.packed_file is not None and tuple(img.size) == (W, H)
    px = np.empty(W * H * 4, np.float32)
    img.pixels.foreach_get(px)
    top = px.reshape(H, W, 4)[H - 1, :, 0]
    np.testing.assert_allclose(top * 255, np.arange(W) * 15, atol=0.5)


def test_non_blocking_start_does_not_wait_for_the_worker(user_scene, fake_worker, tmp_path, monkeypatch):
    """start() only launches the process; the hello arrives through poll() (the UI never waits),
    and the worker is then kept for the next run."""
    photo = tmp_path / "hall.png"
    photo.write_bytes(b"x")
    job = reconstruct.ReconstructJob(str(photo))
    job.start()
    assert job.state == "loading" and job.stage == "worker" and job.worker.hello is None
    deadline = time.time() + 30
    while job.poll() not in ("ready", "failed") and time.time() < deadline:
        time.sleep(0.01)
    assert job.state == "ready", job.error
    job.finish()
    assert worker_client.live_worker(sys.executable) is job.worker
    again = reconstruct.ReconstructJob(str(photo))
    again.start()
    assert again.worker is job.worker and again.state == "predicting"   # weights already loaded
    again.cancel()


def test_non_blocking_start_reports_a_worker_without_torch(user_scene, fake_worker, tmp_path, monkeypatch):
    monkeypatch.setenv("FAKE_NO_TORCH", "1")
    photo = tmp_path / "hall.png"
    photo.write_bytes(b"x")
    before = snapshot()
    job = reconstruct.ReconstructJob(str(photo))
    job.start()
    deadline = time.time() + 30
    while job.poll() == "loading" and time.time() < deadline:
        time.sleep(0.01)
    assert job.state == "failed" and "torch is not installed" in job.error and sys.executable in job.error
    assert not job.worker.alive() and worker_client.live_worker(sys.executable) is None
    assert snapshot() == before


# -- the head start built while the network runs (prebuild.py) ----------------------------------
# A build that takes it makes exactly what a plain build makes; a prebuild that cannot be used,
# or a run that fails or is cancelled after it, leaves nothing behind.
PH, PW = 21, 34


def prebuild_prediction(holes: bool = False) -> Prediction:
    u, v = np.meshgrid(np.arange(PW) + 0.5, np.arange(PH) + 0.5)
    rays = np.stack([(u - PW / 2) / 25, (v - PH / 2) / 25, np.ones_like(u)], -1)
    dist = 2.0 + 0.05 * u + 0.5 * (u > PW / 2)          # with a depth jump
    if holes:
        dist[3:6, 4:9] = np.nan
    rng = np.random.default_rng(3)
    img = rng.integers(0, 255, (PH, PW, 3), dtype=np.uint8)
    conf = rng.random((PH, PW)).astype(np.float32)
    return Prediction.from_rays(rays, dist, image=img, confidence=conf)


def _attr(data, name: str, prop: str = "value") -> np.ndarray:
    a = data.attributes[name]
    width = {"vector": 3 if a.data_type == "FLOAT_VECTOR" else 2, "color": 4}.get(prop, 1)
    if a.data_type == "INT32_2D":
        width = 2
    out = np.empty(len(a.data) * width, np.float64 if a.data_type.startswith("FLOAT") else np.int64)
    a.data.foreach_get(prop, out)
    return out


def mesh_arrays(obj) -> dict:
    m = obj.data
    return {"position": _attr(m, "position", "vector"), "corner_vert": _attr(m, ".corner_vert"),
            "edges": _attr(m, ".edge_verts"), "uv": _attr(m, "UVMap", "vector"),
            "distance": _attr(m, "distance"), "confidence": _attr(m, "confidence"),
            "stretch": _attr(m, "stretch"), "materials": [x.name for x in m.materials]}


def cloud_arrays(obj) -> dict:
    c = obj.data
    return {"position": _attr(c, "position", "vector"), "radius": _attr(c, "radius"),
            "color": _attr(c, "Color", "color"), "confidence": _attr(c, "confidence"),
            "attributes": sorted(a.name for a in c.attributes if not a.name.startswith(".")),
            "materials": [x.name for x in c.materials]}


def counts() -> dict:
    return {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "pointclouds", "images",
                                                    "materials", "node_groups", "scenes")}


def compare(plain: dict, fast: dict) -> None:
    for kind, arrays in (("mesh", mesh_arrays), ("points", cloud_arrays)):
        a, b = arrays(plain[kind]), arrays(fast[kind])
        for key in a:
            if key == "materials":
                assert len(a[key]) == len(b[key]) == 1
            else:
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{kind} {key}")
    pa, pb = np.empty(PW * PH * 4, np.float32), np.empty(PW * PH * 4, np.float32)
    plain["image"].pixels.foreach_get(pa)
    fast["image"].pixels.foreach_get(pb)
    np.testing.assert_array_equal(pa, pb)
    assert fast["image"].packed_file is not None


@pytest.mark.parametrize("holes", [False, True])
@pytest.mark.parametrize("step", [1, 3])
def test_a_build_from_a_prebuild_makes_what_a_plain_build_makes(bpy_fresh, holes, step):
    pred = prebuild_prediction(holes)
    kw = dict(fit=FixedFit(), mesh_step=step, points_step=step)
    before = counts()
    plain = reconstruct.build_from_prediction(pred, "plain", **kw)
    made_plain = {k: v - before[k] for k, v in counts().items()}
    before = counts()
    pre = prebuild(pred.image, "fast", reconstruct.OUTPUTS, mesh_step=step, points_step=step)
    pre_image, pre_mesh, pre_cloud = pre.image, pre.mesh, pre.cloud
    fast = reconstruct.build_from_prediction(pred, "fast", prebuilt=pre, **kw)
    assert fast["image"] == pre_image
    # Same datablocks: with holes the prebuilt mesh and cloud did not fit and are gone again.
    assert {k: v - before[k] for k, v in counts().items()} == made_plain
    compare(plain, fast)
    if not holes:   # the prebuilt ones were used, under the build's names
        assert fast["mesh"].data == pre_mesh and fast["points"] == pre_cloud
        assert fast["mesh"].data.name == "fast Mesh" and fast["points"].name == "fast Points"


def test_a_prebuild_for_another_image_size_or_grid_is_removed(bpy_fresh):
    pred = prebuild_prediction()
    before = counts()
    reconstruct.build_from_prediction(pred, "plain", fit=FixedFit())
    made_plain = {k: v - before[k] for k, v in counts().items()}
    for pixels, step in ((pred.image[:-1], None), (pred.image, 2)):
        before = counts()
        pre = prebuild(pixels, "other", reconstruct.OUTPUTS, mesh_step=step)
        reconstruct.build_from_prediction(pred, "other", prebuilt=pre, fit=FixedFit())
        assert {k: v - before[k] for k, v in counts().items()} == made_plain


def test_a_failing_build_also_removes_the_prebuild(user_scene, monkeypatch):
    pred = prebuild_prediction()
    before = snapshot()
    pre = prebuild(pred.image, "broken", reconstruct.OUTPUTS)
    assert snapshot() != before                       # orphan datablocks exist meanwhile …
    assert not any(o.users_collection for o in bpy.data.objects if o.name.startswith("broken"))

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr("unik3d_blender.geometry.mesh.fill_mesh", broken)
    with pytest.raises(RuntimeError):
        reconstruct.build_from_prediction(pred, "broken", prebuilt=pre, fit=FixedFit())
    assert snapshot() == before                       # … and none afterwards


def test_prebuild_refuses_what_is_not_decoded_pixels(bpy_fresh):
    before = counts()
    for bad in (np.zeros((4, 5), np.uint8), np.zeros((4, 5, 3), np.float32), "image.png"):
        with pytest.raises(ValueError):
            prebuild(bad, "bad", reconstruct.OUTPUTS)
    assert counts() == before


def test_the_job_prebuilds_while_the_network_runs_and_a_crash_then_leaves_nothing(
        user_scene, fake_worker, tmp_path):
    before = snapshot()
    crash = tmp_path / "late-crash.png"
    crash.write_bytes(b"x")
    job = reconstruct.ReconstructJob(str(crash))
    with pytest.raises(AddonError, match="Segmentation fault"):
        job.run()
    assert "prebuild" in job.timings and job.prebuild_error is None
    assert snapshot() == before
    # A run that goes through uses the prebuild (its mesh keeps the prebuilt datablock).
    good = tmp_path / "good.png"
    good.write_bytes(b"x")
    job = reconstruct.ReconstructJob(str(good))
    made = job.run()
    assert "prebuild" in job.timings and job.prebuild_error is None
    assert made["mesh"].data.name == "good Mesh" and len(made["points"].data.points) == 8 * 6
