"""Reconstruct Strip along an animated camera: each frame's geometry in world space.

The tracked camera is keyed on the timeline with the true pose of the video frame the strip shows
there (as a camera imported from a tracker would be); the shot's predictions are the exact
distances of the analytic set (synth/moving_set.py). Every frame's geometry must then lie on the set
itself, and only at the right frame.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from synth.moving_set import Truth, truth_runner  # noqa: E402
from synth import tracked_shot  # noqa: E402
from synth.tracked_shot import make_clip  # noqa: E402
from tests.test_video_blender import _scene_counts, add_movie  # noqa: E402
from unik3d_blender import video as uvideo  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.video import along, shot  # noqa: E402

START = 10  # the strip starts at timeline frame 10: timeline t shows video frame t − 9
CAMERA_SCALE = 0.5  # a solve scaled with Set Scale carries its scale on the camera object


def keyed_camera(scene, truth: Truth, name: str = "Tracked"):
    return tracked_shot.keyed_camera(scene, truth, name, start=START, scale=CAMERA_SCALE)


def world_vertices(obj, scene, t: int) -> np.ndarray:
    scene.frame_set(t)
    dg = bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(dg)
    mesh = ev.data
    co = np.zeros(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    m = np.array(ev.matrix_world)
    return co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def relative_error(truth: Truth, world: np.ndarray, v: int) -> float:
    centre = truth.camera_matrix(v)[:3, 3]
    ref = truth.world_points(v)
    return float(np.max(np.linalg.norm(world - ref, axis=1) / np.linalg.norm(ref - centre, axis=1)))


def _camera_state(cam, scene, frames) -> list:
    out = []
    for t in frames:
        scene.frame_set(t)
        out.append(np.array(cam.matrix_world))
    keys = [tuple(k.co) for fc in cam.animation_data.action.fcurves for k in fc.keyframe_points] \
        if hasattr(cam.animation_data.action, "fcurves") else []
    return [np.array(out), keys, cam.data.lens, len(cam.constraints)]


@pytest.fixture
def scene_with_camera(bpy_fresh, tmp_path):
    truth = Truth(n=8)
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    strip = add_movie(scene, movie, frame_start=START)
    cam = keyed_camera(scene, truth)
    return truth, scene, strip, cam


def test_geometry_lies_on_the_set_at_every_frame(scene_with_camera, tmp_path):
    truth, scene, strip, cam = scene_with_camera
    timeline = range(START, START + truth.n)
    before = _camera_state(cam, scene, timeline)
    summary = uvideo.reconstruct_strip(strip, scene, runner=truth_runner(truth),
                                       cache_dir=str(tmp_path / "c"), along_camera="Tracked")
    objs = summary["objects"]
    assert summary["done"] == truth.n
    for t in timeline:
        v = t - START + 1
        mesh_world = world_vertices(objs["mesh"], scene, t)
        assert relative_error(truth, mesh_world, v) < 0.01, t
        # Frame-exact: the neighbouring frame's set is more than 1 % away.
        w = v + 1 if v < truth.n else v - 1
        assert relative_error(truth, mesh_world, w) > 0.01
        # The rig's own camera rides along at the tracked pose, unscaled.
        rig_cam = np.array(objs["camera"].evaluated_get(bpy.context.evaluated_depsgraph_get())
                           .matrix_world)
        np.testing.assert_allclose(rig_cam, truth.camera_matrix(v), atol=1e-5)
    # The reconstructed lens is on the rig's camera (exact pinhole rays: f = 56 px of 64).
    assert objs["camera"].data.lens == pytest.approx(truth.f_px * 36.0 / truth.width, rel=1e-4)
    # The tracked camera is only read.
    after = _camera_state(cam, scene, timeline)
    np.testing.assert_array_equal(after[0], before[0])
    assert after[1:] == before[1:]


def test_cancel_and_resume_keep_following_the_camera(scene_with_camera, tmp_path):
    truth, scene, strip, cam = scene_with_camera
    cache = str(tmp_path / "c")
    runner = truth_runner(truth)
    calls = {"n": 0}

    def cancelling(request, on_event):
        def counted(msg):
            on_event(msg)
            calls["n"] += 1
            if calls["n"] == 3:
                raise shot.Cancelled()
        return runner(request, counted)

    with pytest.raises(shot.Cancelled):
        uvideo.reconstruct_strip(strip, scene, runner=cancelling, cache_dir=cache,
                                 along_camera="Tracked")
    (coll,) = [c for c in bpy.data.collections if c.get("unik3d_video_cache")]
    mesh = next(o for o in coll.objects if o.get("unik3d_video_cache"))
    assert relative_error(truth, world_vertices(mesh, scene, START + 1), 2) < 0.01
    summary = uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=cache,
                                       along_camera="Tracked")
    assert summary["objects"]["mesh"] == mesh and summary["done"] == truth.n
    rig = summary["objects"]["rig"]
    assert [c.name for c in rig.constraints] == [along.LOCATION, along.ROTATION]
    for t in (START, START + 4, START + truth.n - 1):
        assert relative_error(truth, world_vertices(mesh, scene, t), t - START + 1) < 0.01
    # Run again without the camera: the rig stands still again (camera-local shot).
    uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=cache)
    assert len(rig.constraints) == 0


@pytest.mark.parametrize("kind,needle", [("still", "is not animated"), ("missing", "no object"),
                                         ("empty", "not a camera")])
def test_bad_along_camera_is_refused_with_nothing_built(scene_with_camera, tmp_path, kind, needle):
    truth, scene, strip, _ = scene_with_camera
    if kind == "still":
        name = "Still"
        scene.collection.objects.link(bpy.data.objects.new(name, bpy.data.cameras.new(name)))
    elif kind == "empty":
        name = "Empty"
        scene.collection.objects.link(bpy.data.objects.new(name, None))
    else:
        name = "Nope"
    before = _scene_counts()
    with pytest.raises(AddonError) as err:
        uvideo.reconstruct_strip(strip, scene, runner=truth_runner(truth),
                                 cache_dir=str(tmp_path / "c"), along_camera=name)
    msg = str(err.value)
    assert needle in msg and name in msg and "\n" not in msg, msg
    assert _scene_counts() == before
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("extra,needle", [(["--along-camera", "Nope"], "no object of that name"),
                                          (["--open", "{tmp}/none.blend"], ".blend file not found"),
                                          (["--stabilise", "wobbly"], "stabilise must be off, scale or scale+lens")])
def test_cli_refuses_a_bad_along_camera(tmp_path, extra, needle):
    from tests.test_video_blender import _cli
    movie = make_clip(tmp_path / "plate.mkv", n=3)
    out = tmp_path / "shot.blend"
    args = [str(movie), "--frames", "1-2", *[a.format(tmp=tmp_path) for a in extra], "-o", str(out)]
    res = _cli(args, tmp_path)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr
    assert not out.exists()
