"""stabilise = scale: per-frame scale noise (a network that gets each frame's scale a little
wrong) is smoothed over time, the factors are stored on the shot, cancel and resume give the same
shot as one run. The predictions are the analytic set's exact distances times a known per-frame
factor, so the remaining per-frame scale error is measured exactly."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from synth.moving_set import Truth, truth_runner  # noqa: E402
from tests.test_shot_along import START, keyed_camera, world_vertices  # noqa: E402
from synth.tracked_shot import make_clip  # noqa: E402
from tests.test_video_blender import _scene_counts, add_movie  # noqa: E402
from unik3d_blender import video as uvideo  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.video import pc2, shot  # noqa: E402
from unik3d_blender.video.grid import Grid  # noqa: E402

N = 16
NOISE = np.exp(0.05 * np.random.default_rng(7).standard_normal(N + 1))  # ~5 % per frame


def noisy(v: int) -> float:
    return float(NOISE[v])


def scale_errors(truth: Truth, pc2_path) -> np.ndarray:
    """Per-frame log of (cached distance / true distance), median over the grid."""
    _, data = pc2.read(pc2_path)
    grid = Grid(truth.width, truth.height, 1)
    out = []
    for i in range(len(data)):
        ref = np.linalg.norm(grid.positions(truth.prediction(i + 1)["points"]), axis=1)
        got = np.linalg.norm(np.asarray(data[i]), axis=1)
        out.append(np.median(np.log(got / ref)))
    return np.array(out)


def _run(tmp_path, along: bool, mode: str, runner=None, name="c"):
    truth = Truth(n=N)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    movie = tmp_path / "plate.mkv"
    if not movie.exists():
        make_clip(movie, n=N)
    strip = add_movie(scene, movie, frame_start=START)
    if along:
        keyed_camera(scene, truth)
    summary = uvideo.reconstruct_strip(
        strip, scene, runner=runner or truth_runner(truth, noisy), cache_dir=str(tmp_path / name),
        along_camera="Tracked" if along else None, stabilise=mode)
    return truth, scene, summary


@pytest.mark.parametrize("along", [True, False], ids=["known-motion", "same-pixels"])
def test_stabilise_scale_lowers_the_flicker_and_keeps_the_scale(bpy_fresh, tmp_path, along):
    truth, _, off = _run(tmp_path, along, "off", name="off")
    err_off = scale_errors(truth, off["cache"])
    flicker_off = np.std(err_off)
    truth, scene, on = _run(tmp_path, along, "scale", name="on")
    err = scale_errors(truth, on["cache"])
    flicker_on = np.std(err)
    assert flicker_off > 0.03
    assert flicker_on < 0.4 * flicker_off, (flicker_on, flicker_off)
    assert abs(np.mean(err) - np.mean(err_off)) < 0.005  # the average (metric) scale stays
    # The factors are on the shot: summary, cache JSON, collection.
    factors = on["scales"]
    assert len(factors) == N
    meta = json.loads(Path(on["meta"]).read_text())
    assert meta["stabilise"] == {"mode": "scale", "scales": factors}
    assert list(on["objects"]["collection"]["unik3d_scale_factors"]) == pytest.approx(factors)
    # The objects play the stabilised cache.
    if along:
        _, data = pc2.read(on["cache"])
        m = truth.camera_matrix(5)
        local = np.asarray(data[4], np.float64)
        want = local @ m[:3, :3].T + m[:3, 3]
        np.testing.assert_allclose(world_vertices(on["objects"]["mesh"], scene, START + 4), want,
                                   atol=1e-4)


def test_cancel_and_resume_stabilise_like_one_run(bpy_fresh, tmp_path):
    truth = Truth(n=N)
    runner = truth_runner(truth, noisy)
    calls = {"n": 0}

    def cancelling(request, on_event):
        def counted(msg):
            on_event(msg)
            calls["n"] += 1
            if calls["n"] == 5:
                raise shot.Cancelled()
        return runner(request, counted)

    _, _, single = _run(tmp_path, True, "scale", name="one")
    single_data = np.array(pc2.read(single["cache"])[1])
    with pytest.raises(shot.Cancelled):
        _run(tmp_path, True, "scale", runner=cancelling, name="two")
    meta_path = tmp_path / "two" / f"frames_000001-{N:06d}.json"
    assert "stabilise" not in json.loads(meta_path.read_text())  # nothing scaled half-way
    scene = bpy.context.scene
    strip = next(iter(getattr(scene.sequence_editor, "strips", None) or scene.sequence_editor.sequences))
    resumed = uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(tmp_path / "two"),
                                       along_camera="Tracked", stabilise="scale")
    assert resumed["scales"] == pytest.approx(single["scales"], rel=1e-6)
    a = np.asarray(pc2.read(resumed["cache"])[1])
    np.testing.assert_allclose(a, single_data, rtol=1e-6, atol=1e-6)
    # Running the finished shot again changes nothing (never scaled twice).
    again = uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(tmp_path / "two"),
                                     along_camera="Tracked", stabilise="scale")
    np.testing.assert_array_equal(np.asarray(pc2.read(again["cache"])[1]), a)


def test_bad_stabilise_mode_is_refused(bpy_fresh, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, make_clip(tmp_path / "plate.mkv", n=3), frame_start=1)
    before = _scene_counts()
    with pytest.raises(AddonError) as err:
        uvideo.reconstruct_strip(strip, scene, runner=truth_runner(Truth(n=3)),
                                 cache_dir=str(tmp_path / "c"), stabilise="wobbly")
    assert "stabilise must be off, scale or scale+lens, got 'wobbly'" in str(err.value) and "\n" not in str(err.value)
    assert _scene_counts() == before


_rng = np.random.default_rng(11)
LENS_NOISE = np.exp(0.03 * _rng.standard_normal(N + 1))  # ~3 % focal
CENTRE_NOISE = 1.5 * _rng.standard_normal((N + 1, 2))    # ~1.5 px principal point


def lens_noise_runner(truth: Truth):
    """A network that gets each frame's focal length ~3 % and principal point ~1.5 px wrong (its
    distances are right)."""
    import os

    def runner(request, on_event):
        os.makedirs(request["out_dir"], exist_ok=True)
        for i, v in enumerate(request["frames"]):
            pred = truth.prediction(int(v))
            f = truth.f_px * float(LENS_NOISE[v])
            cx, cy = np.array([truth.width, truth.height]) / 2 + CENTRE_NOISE[v]
            u, w = np.meshgrid(np.arange(truth.width) + 0.5, np.arange(truth.height) + 0.5)
            wrong = np.stack([(u - cx) / f, (w - cy) / f, np.ones_like(u)], -1)
            wrong /= np.linalg.norm(wrong, axis=-1, keepdims=True)
            dist = np.linalg.norm(pred["points"], axis=-1, keepdims=True)
            np.savez(os.path.join(request["out_dir"], f"frame_{int(v):06d}.npz"),
                     points=(wrong * dist).astype(np.float32), image=pred["image"],
                     frame=np.int64(v))
            on_event({"event": "frame", "frame": int(v), "done": i + 1,
                      "total": len(request["frames"])})
        return {"ok": True}

    return runner


def _fitted(truth: Truth, pc2_path) -> np.ndarray:
    """Per-frame (fx, fy, cx, cy) of the cached rays."""
    from unik3d_blender.video.project import fit_pinhole_grid
    _, data = pc2.read(pc2_path)
    g = Grid(truth.width, truth.height, 1)
    return np.array([fit_pinhole_grid(np.asarray(d), g.rows, g.cols)[0] for d in data])


def test_scale_and_lens_smooths_the_lens_and_the_camera_matches_the_geometry(bpy_fresh, tmp_path):
    from bpy_extras.object_utils import world_to_camera_view
    truth = Truth(n=N)
    _, _, off = _run(tmp_path, True, "off", runner=lens_noise_runner(truth), name="off")
    fit_off = _fitted(truth, off["cache"])
    spread_off = np.std(np.log(fit_off[:, 0]))
    truth, scene, on = _run(tmp_path, True, "scale+lens", runner=lens_noise_runner(truth), name="on")
    fit_on = _fitted(truth, on["cache"])
    spread_on = np.std(np.log(fit_on[:, 0]))
    assert spread_off > 0.02 and spread_on < 0.4 * spread_off, (spread_on, spread_off)
    assert np.std(fit_on[:, 2]) < 0.5 * np.std(fit_off[:, 2])  # the principal point too
    # The rig camera's keyed lens projects every frame's geometry onto its own pixels.
    scene.render.resolution_x, scene.render.resolution_y = truth.width, truth.height
    scene.render.resolution_percentage = 100
    cam = on["objects"]["camera"]
    g = Grid(truth.width, truth.height, 1)
    rows, cols = g.pixels()
    from mathutils import Vector
    for t in (START, START + 7, START + N - 1):
        world = world_vertices(on["objects"]["mesh"], scene, t)
        ndc = np.array([world_to_camera_view(scene, cam, Vector(p))[:2] for p in world[::37]])
        px = np.stack([ndc[:, 0] * truth.width, (1 - ndc[:, 1]) * truth.height], 1)
        want = np.stack([cols[::37] + 0.5, rows[::37] + 0.5], 1)
        assert np.abs(px - want).max() < 0.05, (t, np.abs(px - want).max())
    # The records (and the summary's lens figures) follow the smoothed lens.
    meta = shot.load_meta(on["meta"])
    focals = np.array([r["lens"]["lens"] for r in meta["records"]])
    assert np.std(np.log(focals)) < 0.4 * spread_off
