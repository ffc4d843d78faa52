"""Scale Solve to Metres on a clip solved by Blender's own camera solver.

The reconstruction's cameras and the tracks' bundles cannot be written from Python, so the clip is
solved for real: markers are the exact projections of points on an analytic set (synth/moving_set.py)
seen by a known moving camera, and Blender's solver (libmv) recovers that path up to a scale of its
choosing; the camera that follows the solve is then scaled by 0.37 as a user might have done. The
ground-truth factor is what maps the solved camera path onto the true one; the shot's predictions
are the exact distances (truth_runner), so the factor must come back within 2 %.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from synth.moving_set import Truth, truth_runner  # noqa: E402
from synth.tracked_shot import add_tracks, clip_context, make_clip, solved_clip, solver_camera  # noqa: E402
from unik3d_blender import video as uvideo  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.video import clip_scale, solve_scale  # noqa: E402

USER_SCALE = 0.37


def world_centres(scene, cam, frames) -> np.ndarray:
    out = []
    for f in frames:
        scene.frame_set(f)
        out.append(np.array(cam.matrix_world.translation))
    return np.array(out)


def path_lengths(centres: np.ndarray) -> np.ndarray:
    return np.linalg.norm(centres[1:] - centres[0], axis=1)


@pytest.fixture
def setup(bpy_fresh, tmp_path):
    truth = Truth()
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    clip = solved_clip(movie, truth)
    cam = solver_camera(scene, clip, USER_SCALE)
    uvideo.reconstruct_video(str(movie), None, n_frames=truth.n, cache_dir=tmp_path / "cache",
                             runner=truth_runner(truth), scene=scene)
    return truth, movie, scene, clip, cam


def test_scale_solve_recovers_the_factor_from_ground_truth(setup):
    truth, _, scene, clip, cam = setup
    frames = list(range(1, truth.n + 1))
    true_lengths = path_lengths(np.array([truth.camera_matrix(f)[:3, 3] for f in frames]))
    before = world_centres(scene, cam, frames)
    expected = float(np.median(true_lengths / path_lengths(before)))
    # The solver picked its own scale and the camera was scaled on top: far from metric.
    assert abs(expected - 1.0) > 0.5

    report = clip_scale.scale_solve(clip, scene)
    assert report["factor"] == pytest.approx(expected, rel=0.02)
    assert report["tracks"] >= 30 and report["frames"] == truth.n
    assert report["spread"] < 0.01
    assert report["object"] == cam
    # Blender's own constraint now moves the camera along the true path, in metres.
    after = world_centres(scene, cam, frames)
    np.testing.assert_allclose(path_lengths(after), true_lengths, rtol=0.02)
    # Applied the way Set Scale applies it: scale and location of the camera multiplied.
    assert cam.scale[0] == pytest.approx(USER_SCALE * report["factor"], rel=1e-5)
    assert cam.location[0] == pytest.approx(0.3 * report["factor"], rel=1e-5)
    # Measured as it now stands, the solve is metric: a second run finds 1.
    again = clip_scale.scale_solve(clip, scene, apply=False)
    assert again["factor"] == pytest.approx(1.0, rel=1e-3)


def test_scale_solve_scales_the_parent_like_set_scale(setup):
    _, _, scene, clip, cam = setup
    rig = bpy.data.objects.new("Rig", None)
    scene.collection.objects.link(rig)
    cam.parent = rig
    factor = clip_scale.scale_solve(clip, scene, apply=False)["factor"]
    report = clip_scale.scale_solve(clip, scene)
    assert report["object"] == rig and report["factor"] == pytest.approx(factor, rel=1e-6)
    assert rig.scale[0] == pytest.approx(factor, rel=1e-5)
    assert tuple(cam.scale) == pytest.approx((USER_SCALE,) * 3)


def _state(scene):
    return [(o.name, tuple(o.location), tuple(o.scale)) for o in scene.objects]


def _refuses(needle: str, fn, scene) -> None:
    before = _state(scene)
    with pytest.raises(AddonError) as err:
        fn()
    msg = str(err.value)
    assert needle in msg and "\n" not in msg, msg
    assert _state(scene) == before


def test_scale_solve_refuses_bad_input_and_changes_nothing(setup, tmp_path):
    truth, movie, scene, clip, cam = setup
    # A clip that was never solved.
    unsolved = solved_clip(movie, truth, solve=False)
    cam.constraints[0].clip = unsolved
    _refuses("has no camera solve", lambda: clip_scale.scale_solve(unsolved, scene), scene)
    cam.constraints[0].clip = clip
    # No camera follows the solve.
    cam.constraints[0].clip = None
    _refuses("follows its solve", lambda: clip_scale.scale_solve(clip, scene), scene)
    cam.constraints[0].clip = clip
    # Predictions of other footage (the camera took another path): the tracks disagree.
    other = Truth(yaw_deg=9.0, start=(2.5, 4.5, 1.5), step=(-0.3, -0.2, -0.1))
    uvideo.reconstruct_video(str(movie), None, n_frames=truth.n, cache_dir=tmp_path / "other",
                             runner=truth_runner(other), scene=scene)
    wrong = tmp_path / "other" / f"frames_000001-{truth.n:06d}.json"
    _refuses("disagree on the scale", lambda: clip_scale.scale_solve(clip, scene, wrong), scene)
    # An object track.
    clip.tracking.objects.new("Prop")
    clip.tracking.objects.active = clip.tracking.objects["Prop"]
    _refuses("is an object track", lambda: clip_scale.scale_solve(clip, scene), scene)


def test_scale_solve_refuses_tracks_without_bundles_and_too_few_tracks(setup):
    truth, _, scene, clip, cam = setup
    # Tracks added after the solve have no bundle; with the solved ones deleted none has one.
    with clip_context(clip):
        for track in clip.tracking.tracks:
            track.select = True
        bpy.ops.clip.delete_track(confirm=False)
    assert clip.tracking.objects.active.reconstruction.is_valid
    add_tracks(clip, truth, truth.track_points(10, seed=3), prefix="N")
    _refuses("none of its 10 tracks has a bundle", lambda: clip_scale.scale_solve(clip, scene), scene)


def test_scale_solve_refuses_too_few_tracks(bpy_fresh, tmp_path):
    truth = Truth()
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    clip = solved_clip(movie, truth)
    solver_camera(scene, clip, USER_SCALE)
    # Only three tracks keep markers that count (muted markers are not used).
    uvideo.reconstruct_video(str(movie), None, n_frames=truth.n, cache_dir=tmp_path / "c",
                             runner=truth_runner(truth), scene=scene)
    for track in list(clip.tracking.tracks)[3:]:
        for marker in track.markers:
            marker.mute = True
    _refuses("only 3 tracks", lambda: clip_scale.scale_solve(clip, scene), scene)


def test_estimate_scale_is_robust_to_a_minority_of_wrong_tracks():
    rng = np.random.default_rng(1)
    ids = np.repeat(np.arange(20), 15)
    solved = rng.uniform(1, 5, ids.size)
    predicted = 2.5 * solved * (1 + 0.02 * rng.standard_normal(ids.size))
    predicted[ids < 4] *= 3.0  # four tracks on a thing that moves
    result = solve_scale.estimate_scale(ids, ids, predicted, solved)
    assert result.factor == pytest.approx(2.5, rel=0.01) and result.tracks == 20


def test_sample_distance_is_bilinear_on_surfaces_and_nearest_across_edges():
    rows, cols = np.array([0, 2, 4]), np.array([0, 2, 3])
    dist = np.array([[1.0, 1.08, 5.0]] * 3)
    got = solve_scale.sample_distance(dist, rows, cols, np.array([1.5, 3.2, 2.6]),
                                      np.array([2.5, 0.5, 0.5]))
    assert got[0] == pytest.approx(1.04)      # halfway between columns 0 and 2
    assert got[1] == pytest.approx(5.0)       # nearer column 3, across a depth edge
    assert got[2] == pytest.approx(1.08)      # nearer column 2


def test_operator_scales_the_solve_and_reports_refusals(setup):
    from unik3d_blender.ui import strip_ops as ui
    _, _, scene, clip, cam = setup
    ui.register()
    try:
        expected = clip_scale.scale_solve(clip, scene, apply=False)["factor"]
        with clip_context(clip):
            assert bpy.ops.unik3d.scale_solve.poll()
            assert bpy.ops.unik3d.scale_solve(measure_only=True) == {"FINISHED"}
            assert tuple(cam.scale) == pytest.approx((USER_SCALE,) * 3)
            assert bpy.ops.unik3d.scale_solve() == {"FINISHED"}
        assert cam.scale[0] == pytest.approx(USER_SCALE * expected, rel=1e-5)
        before = _state(scene)
        cam.constraints[0].clip = None
        with clip_context(clip), pytest.raises(RuntimeError, match="follows its solve"):
            bpy.ops.unik3d.scale_solve()
        assert _state(scene) == before
    finally:
        ui.unregister()


def test_cli_reconstructs_along_the_solved_camera_and_scales_the_solve(bpy_fresh, tmp_path,
                                                                       monkeypatch):
    """`--open tracked.blend --along-camera Solved --scale-solve CLIP`, in-process with the exact
    predictions standing in for the worker."""
    from unik3d_blender.cli import video as video_cli
    truth = Truth()
    movie = make_clip(tmp_path / "plate.mkv", n=truth.n)
    scene = bpy.context.scene
    clip = solved_clip(movie, truth)
    solver_camera(scene, clip, USER_SCALE)
    tracked = tmp_path / "tracked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(tracked))
    from unik3d_blender.video import reconstruct as video_reconstruct
    monkeypatch.setattr(video_reconstruct, "worker_runner", lambda options: truth_runner(truth))
    out = tmp_path / "shot.blend"
    rc = video_cli.main([str(movie), "--open", str(tracked), "--along-camera", "Solved",
                         "--scale-solve", clip.name, "--cache", str(tmp_path / "c"), "-o", str(out),
                         "--fuse", "2", "--fuse-mesh", "--fuse-ply", str(tmp_path / "set.ply")])
    assert rc == 0 and out.exists()
    assert (tmp_path / "set.ply").stat().st_size > 1000
    bpy.ops.wm.open_mainfile(filepath=str(out))
    scene = bpy.context.scene
    cam = bpy.data.objects["Solved"]
    rig = next(o for o in bpy.data.objects if o.get("unik3d_along_camera") == "Solved")
    fused = sorted(o.type for o in bpy.data.objects if o.get("unik3d_fused_frames") == 6)
    assert len(fused) == 2 and any(len(o.data.polygons) for o in bpy.data.objects
                                   if o.get("unik3d_fused_frames") and o.type == "MESH")
    factor = cam["unik3d_solve_scale"]
    assert cam.scale[0] == pytest.approx(USER_SCALE * factor, rel=1e-5)
    # Measured again on the saved file, the solve is metric, and the rig rides with the camera.
    again = clip_scale.scale_solve(bpy.data.movieclips[0], scene, apply=False)
    assert again["factor"] == pytest.approx(1.0, rel=1e-3)
    scene.frame_set(5)
    np.testing.assert_allclose(np.array(rig.matrix_world.translation),
                               np.array(cam.matrix_world.translation), atol=1e-5)
