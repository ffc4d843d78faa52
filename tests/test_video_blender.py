"""Video strips → animated shot in Blender (bpy module): frame-exact, streamed, resumable, chunked.

The worker is replaced by `model.video.predict_frames` bound to the deterministic FakePredictor
(tests/test_video.py), called in-process through the same `runner(request, on_event)` seam the
real worker client uses, so every check is exact: the geometry evaluated at timeline frame t must
equal the fake model's output for exactly the video frame the strip shows at t.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from model import video as model_video  # noqa: E402
from synth.frame_runner import threaded_runner  # noqa: E402
from synth.tracked_shot import frame_image, make_clip  # noqa: E402
from synth.tracked_shot import frame_number as frame_number_of  # noqa: E402
from tests.test_video import FakePredictor  # noqa: E402
from unik3d_blender import video as uvideo  # noqa: E402
from unik3d_blender.errors import AddonError  # noqa: E402
from unik3d_blender.video import pc2, shot  # noqa: E402
from unik3d_blender.video.grid import Grid  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class FakeRunner:
    """`predict_frames` on the FakePredictor through `synth.frame_runner.threaded_runner` (a thread
    beside Blender, events handled on the main thread, errors as ok:false replies, as over the worker
    protocol). `cancel_after=k` stops the work right after its k-th finished frame, as a kill of
    the worker there would (frames after k are never written)."""

    def __init__(self, cancel_after: int | None = None):
        self.predictor = FakePredictor()
        self.cancel_after = cancel_after
        self.requests: list[dict] = []

    def _predict(self, request: dict, emit) -> dict:
        seen = {"n": 0}

        def counted(msg: dict) -> None:
            emit(msg)
            if msg.get("event") == "frame":
                seen["n"] += 1
                if self.cancel_after is not None and seen["n"] >= self.cancel_after:
                    raise shot.Cancelled()

        return model_video.predict_frames(self.predictor, request, counted)

    def __call__(self, request: dict, on_event) -> dict:
        self.requests.append(request)
        return threaded_runner(self._predict)(request, on_event)

    def computed_frames(self) -> list[int]:
        return [frame_number_from_red(c["red"]) for c in self.predictor.calls]


def frame_number_from_red(red: float) -> int:
    return int(round(red / 20.0))


def _strips(scene):
    editor = scene.sequence_editor_create()
    coll = getattr(editor, "strips", None)
    return coll if coll is not None else editor.sequences


def add_movie(scene, clip: Path, channel: int = 1, frame_start: int = 1):
    return _strips(scene).new_movie(clip.stem, str(clip), channel, frame_start)


def expected_positions(v: int, grid: Grid | None = None) -> np.ndarray:
    out = FakePredictor().predict(frame_image(v))
    grid = grid or Grid(64, 48, 1)
    return grid.positions(out["points"])


def expected_lens_mm(v: int) -> float:
    """The FakePredictor's focal length for video frame v (centred pinhole rays, f = w·(0.8 +
    mean red / 1000)) on the fitted 36 mm sensor width."""
    return 36.0 * (0.8 + float(frame_image(v)[..., 0].mean()) / 1000.0)


def evaluated_positions(obj, scene, t: int) -> np.ndarray:
    scene.frame_set(t)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = obj.evaluated_get(depsgraph).data
    co = np.zeros(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3)


def evaluated_points(obj, scene, t: int) -> np.ndarray:
    scene.frame_set(t)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    geometry = obj.evaluated_get(depsgraph).evaluated_geometry()  # keep it alive while reading
    cloud = geometry.pointcloud
    pos = np.zeros(len(cloud.points) * 3, np.float32)
    cloud.attributes["position"].data.foreach_get("vector", pos)
    return pos.reshape(-1, 3)


@pytest.fixture
def clip(tmp_path) -> Path:
    return make_clip(tmp_path / "plate.mkv", n=8)


def _moved_trimmed(scene, clip: Path):
    """Strip starting at timeline frame 10, one source frame dropped (animation offset), one
    timeline frame trimmed at the start: timeline 11 shows source frame 3."""
    strip = add_movie(scene, clip, frame_start=10)
    strip.animation_offset_start = 1
    strip.frame_offset_start = 1
    return strip


def _render_sequencer_frame_number(scene, t: int, path: Path) -> int:
    """Ground truth: what Blender's own Sequencer shows at timeline frame t."""
    scene.frame_set(t)
    scene.render.use_sequencer = True
    scene.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(str(path))
    try:
        px = np.array(img.pixels[:], np.float32).reshape(img.size[1], img.size[0], 4)
    finally:
        bpy.data.images.remove(img)
    return int(round(float(px[..., 0].mean()) * 255 / 20))


def _tiny_render(scene) -> None:
    scene.render.resolution_x, scene.render.resolution_y = 64, 48
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.view_settings.view_transform = "Standard"


@pytest.mark.parametrize("codec,suffix", [("ffv1", "mkv"), ("libx264", "mp4"), ("png", "mov")])
def test_strip_frames_match_what_the_sequencer_shows(bpy_fresh, tmp_path, codec, suffix):
    """Blender's own Sequencer (its FFmpeg) and the worker's PyAV decoding agree on which
    picture is frame N, B-frames (libx264) included, for a moved and trimmed strip."""
    clip = make_clip(tmp_path / f"plate.{suffix}", n=8, codec=codec)
    scene = bpy.context.scene
    _tiny_render(scene)
    strip = _moved_trimmed(scene, clip)
    strip.frame_offset_end = 2
    source = uvideo.strip.from_strip(strip, scene)
    timeline, frames = source.frames()
    assert timeline == [11, 12, 13, 14]
    decoded = {n: frame_number_of(img) for n, img, _ in model_video.iter_frames(clip, frames)}
    for t, v in zip(timeline, frames):
        assert _render_sequencer_frame_number(scene, t, tmp_path / f"seq_{t}.png") == v
        assert decoded[v] == v
    assert frames == [3, 4, 5, 6]


def test_a_strip_runs_with_the_options_it_is_given_fast_mode_included(bpy_fresh, clip, tmp_path, monkeypatch):
    """The public API takes every shot option, precision too, and the worker is asked to load
    exactly those settings (the weights, device and precision of the run)."""
    from unik3d_blender.video import ShotOptions
    from unik3d_blender.worker import client
    from unik3d_blender.worker.protocol import LoadSettings
    fake = FakeRunner()

    class RecordingWorker:
        load_reply = {"ok": True, "precision": "fast"}
        loaded: list = []

        def ensure_loaded(self, settings, on_event=None):
            self.loaded.append(settings)
            return self.load_reply

        def request(self, request, on_event=None):
            return fake(request, on_event)

    worker = RecordingWorker()
    monkeypatch.setattr(client, "get_worker", lambda python=None, root=None: worker)
    scene = bpy.context.scene
    strip = add_movie(scene, clip)
    summary = uvideo.reconstruct_strip(strip, scene, frame_end=2, precision="fast", device="cpu",
                                       python="/no/such/python", cache_dir=str(tmp_path / "c"))
    assert summary["done"] == 2
    assert worker.loaded == [LoadSettings(None, "cpu", False, "fast")]
    options = ShotOptions(precision="Fast", step=2)
    assert options.load_settings.precision == "fast" and options.step == 2
    for bad, message in ((dict(precision="quick"), "precision must be exact or fast"),
                         (dict(step=0), "frame step must be a whole number of frames ≥ 1"),
                         (dict(outputs="mesh,rays"), "a shot cannot make the 'rays' output"),
                         (dict(stabilise="smooth"), "stabilise must be off, scale or scale+lens"),
                         (dict(lens_framez=[1]), "unknown shot option 'lens_framez'")):
        with pytest.raises(AddonError, match=re.escape(message)):
            uvideo.reconstruct_strip(strip, scene, cache_dir=str(tmp_path / "bad"), **bad)
    assert not (tmp_path / "bad").exists()


def test_reconstruct_strip_is_frame_exact_for_a_moved_trimmed_strip(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = _moved_trimmed(scene, clip)
    runner = FakeRunner()
    summary = uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(tmp_path / "c"))
    assert (summary["done"], summary["total"]) == (6, 6)
    objs = summary["objects"]
    mesh, points, cam = objs["mesh"], objs["points"], objs["camera"]
    assert mesh.parent is objs["rig"] and points.parent is objs["rig"]
    assert runner.requests[0]["frames"] == [3, 4, 5, 6, 7, 8]
    # Geometry at every timeline frame is the model's output for exactly the frame shown there.
    for t in range(11, 17):
        v = t - 8
        got = evaluated_positions(mesh, scene, t)
        np.testing.assert_allclose(got, expected_positions(v), atol=1e-6)
        np.testing.assert_allclose(evaluated_points(points, scene, t), got, atol=1e-6)
        assert cam.data.lens == pytest.approx(expected_lens_mm(v), rel=1e-5)
        assert cam.data.shift_x == pytest.approx(0.0, abs=1e-5)
    # Neighbouring frames really differ (so an off-by-one would have failed above).
    assert np.abs(expected_positions(4) - expected_positions(5)).max() > 0.1
    # The cache sits where asked, one sample per frame, and no per-frame npz is left behind.
    head = pc2.read_header(summary["cache"])
    assert (head["samples"], head["points"]) == (6, 64 * 48)
    assert not list((tmp_path / "c").rglob("*.npz"))


def test_footage_texture_follows_the_strip(bpy_fresh, clip, tmp_path):
    """Render through the shot camera: the mesh's colour is the footage at the frame shown."""
    scene = bpy.context.scene
    _tiny_render(scene)
    strip = _moved_trimmed(scene, clip)
    summary = uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(),
                                       cache_dir=str(tmp_path / "c"), outputs=("mesh", "camera"))
    scene.camera = summary["objects"]["camera"]
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.render.use_sequencer = False
    for t in (11, 13, 16):
        scene.frame_set(t)
        scene.render.filepath = str(tmp_path / f"r{t}.png")
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        px = np.array(img.pixels[:], np.float32).reshape(48, 64, 4)
        bpy.data.images.remove(img)
        red = float(px[16:32, 16:48, 0].mean()) * 255 / 20
        assert abs(red - (t - 8)) < 0.45, (t, red)


def test_step_samples_every_nth_frame_on_its_timeline_frame(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=5)  # timeline 5..12 shows 1..8
    summary = uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(), step=3,
                                       cache_dir=str(tmp_path / "c"))
    assert summary["total"] == 3
    mesh = summary["objects"]["mesh"]
    for t, v in ((5, 1), (8, 4), (11, 7)):
        np.testing.assert_allclose(evaluated_positions(mesh, scene, t), expected_positions(v), atol=1e-6)
    # Between samples the cache interpolates linearly.
    mid = 0.5 * (expected_positions(1) + expected_positions(4))
    np.testing.assert_allclose(evaluated_positions(mesh, scene, 6),
                               expected_positions(1) + (mid - expected_positions(1)) * 2 / 3, atol=1e-5)


def test_cancel_keeps_a_playable_prefix_and_resume_finishes_identically(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    cache = tmp_path / "c"
    first = FakeRunner(cancel_after=3)
    with pytest.raises(shot.Cancelled):
        uvideo.reconstruct_strip(strip, scene, runner=first, cache_dir=str(cache))
    head = pc2.read_header(cache / "frames_000001-000008.pc2")
    assert head["samples"] == 3
    (coll,) = [c for c in bpy.data.collections if c.get("unik3d_video_cache")]
    mesh = next(o for o in coll.objects if o.get("unik3d_video_cache"))
    for t in (1, 2, 3):
        np.testing.assert_allclose(evaluated_positions(mesh, scene, t), expected_positions(t), atol=1e-6)
    # Past the last finished frame the cache holds it (still a valid, playable mesh).
    np.testing.assert_allclose(evaluated_positions(mesh, scene, 6), expected_positions(3), atol=1e-6)

    second = FakeRunner()
    summary = uvideo.reconstruct_strip(strip, scene, runner=second, cache_dir=str(cache))
    assert second.requests[0]["frames"] == [4, 5, 6, 7, 8]  # resumes at the first missing frame
    assert second.computed_frames() == [4, 5, 6, 7, 8]
    assert summary["objects"]["mesh"] == mesh  # the same objects continue
    assert len([c for c in bpy.data.collections if c.get("unik3d_video_cache")]) == 1
    cam = summary["objects"]["camera"]
    for t in range(1, 9):
        np.testing.assert_allclose(evaluated_positions(mesh, scene, t), expected_positions(t), atol=1e-6)
        # Lens keys from both runs: every frame keyed with its own fit.
        assert cam.data.lens == pytest.approx(expected_lens_mm(t), rel=1e-5)

    single = FakeRunner()
    bpy.ops.wm.read_homefile(use_empty=True)
    strip2 = add_movie(bpy.context.scene, clip, frame_start=1)
    uvideo.reconstruct_strip(strip2, bpy.context.scene, runner=single, cache_dir=str(tmp_path / "one"))
    a = (cache / "frames_000001-000008.pc2").read_bytes()
    b = (tmp_path / "one" / "frames_000001-000008.pc2").read_bytes()
    assert a == b


def test_resume_in_a_new_file_rebuilds_the_objects_from_the_cache(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    cache = tmp_path / "c"
    with pytest.raises(shot.Cancelled):
        uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(cancel_after=2), cache_dir=str(cache))
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    runner = FakeRunner()
    summary = uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(cache))
    assert runner.requests[0]["frames"] == [3, 4, 5, 6, 7, 8]
    for t in (1, 2, 5, 8):
        np.testing.assert_allclose(evaluated_positions(summary["objects"]["mesh"], scene, t),
                                   expected_positions(t), atol=1e-6)


def test_chunked_runs_combine_into_the_single_run(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    chunks = tmp_path / "chunks"
    for frames in ([1, 2, 3, 4], [5, 6, 7, 8]):  # as two farm machines would
        bpy.ops.wm.read_homefile(use_empty=True)
        uvideo.reconstruct_video(str(clip), frames, cache_dir=chunks, n_frames=8, runner=FakeRunner(),
                                 lock_lens=True, lens_frames=list(range(1, 9)), lens_samples=3)
    bpy.ops.wm.read_homefile(use_empty=True)
    single = uvideo.reconstruct_video(str(clip), None, cache_dir=tmp_path / "single", n_frames=8,
                                      runner=FakeRunner(), lock_lens=True, lens_samples=3)
    meta = shot.combine(chunks)
    combined = meta.with_suffix(".pc2").read_bytes()
    assert combined == Path(single["cache"]).read_bytes()
    # The colour and confidence records join too (fusing the combined shot reads them).
    assert (meta.with_suffix(".attrs").read_bytes()
            == Path(single["cache"]).with_suffix(".attrs").read_bytes())
    # A chunk made before records existed: its frames get neutral records, the rest stay.
    first = sorted(chunks.glob("frames_*.attrs"))[0]
    kept = sorted(chunks.glob("frames_*.attrs"))[1].read_bytes()
    first.unlink()
    from unik3d_blender.video import attrs
    records = attrs.read(shot.combine(chunks).with_suffix(".attrs"), Grid(64, 48, 1).n_vertices)
    assert len(records) == 8 and np.isnan(records["confidence"][:4].astype(np.float32)).all()
    assert (records["rgb"][:4] == 128).all() and records[4:].tobytes() == kept
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    objects = shot.build_from_cache(meta, scene)
    for t in (1, 4, 5, 8):
        ref = FakePredictor().predict(frame_image(t), rays=_locked_rays())
        np.testing.assert_allclose(evaluated_positions(objects["mesh"], scene, t),
                                   Grid(64, 48, 1).positions(ref["points"]), atol=1e-6)
    assert objects["camera"].data.get("unik3d_lens_locked") in (None, True)
    assert objects["camera"].data.animation_data is None  # locked: one static lens


def _locked_rays() -> np.ndarray:
    """The lens lock_lens picks on the 8-frame clip with 3 samples: frames 1, 5, 8 → median is 5."""
    return FakePredictor().predict(frame_image(5))["rays"]


def test_combine_refuses_gaps_and_unfinished_chunks(bpy_fresh, clip, tmp_path):
    chunks = tmp_path / "chunks"
    uvideo.reconstruct_video(str(clip), [1, 2, 3], cache_dir=chunks, n_frames=8, runner=FakeRunner())
    uvideo.reconstruct_video(str(clip), [5, 6], cache_dir=chunks, n_frames=8, runner=FakeRunner())
    with pytest.raises(AddonError, match=r"frame 4 is missing between frames_000001-000003\.json and "
                                         r"frames_000005-000006\.json; run that chunk \(--frames 4-4\)"):
        shot.combine(chunks)
    chunks2 = tmp_path / "chunks2"
    uvideo.reconstruct_video(str(clip), [1, 2], cache_dir=chunks2, n_frames=8, runner=FakeRunner())
    with pytest.raises(shot.Cancelled):
        uvideo.reconstruct_video(str(clip), [3, 4, 5], cache_dir=chunks2, n_frames=8,
                                 runner=FakeRunner(cancel_after=1))
    with pytest.raises(AddonError, match="unfinished"):
        shot.combine(chunks2)


def test_combine_takes_engine_chunks_in_order_names_overlaps_and_is_the_same_again(bpy_fresh, clip, tmp_path):
    """Chunks as an engine cuts them (a balanced range, a single frame, run in any order) join into
    the single run; a chunk run again (a retried task) changes nothing, nor does combining again;
    chunks that overlap are refused naming the frames."""
    chunks = tmp_path / "chunks"
    for frames in ([4, 5, 6, 7, 8], [3], [1, 2]):   # 4-8, 3-3, 1-2: finished in this order
        uvideo.reconstruct_video(str(clip), frames, cache_dir=chunks, n_frames=8, runner=FakeRunner())
    single = uvideo.reconstruct_video(str(clip), None, cache_dir=tmp_path / "single", n_frames=8,
                                      runner=FakeRunner())
    first = shot.combine(chunks).with_suffix(".pc2").read_bytes()
    assert first == Path(single["cache"]).read_bytes()
    retried = FakeRunner()
    uvideo.reconstruct_video(str(clip), [3], cache_dir=chunks, n_frames=8, runner=retried)
    assert retried.requests == []   # its frame was there: nothing to do
    meta = shot.combine(chunks)
    assert meta.with_suffix(".pc2").read_bytes() == first
    assert shot.load_meta(meta)["chunks"] == ["frames_000001-000002.pc2", "frames_000003-000003.pc2",
                                              "frames_000004-000008.pc2"]
    uvideo.reconstruct_video(str(clip), [2, 3, 4], cache_dir=chunks, n_frames=8, runner=FakeRunner())
    with pytest.raises(AddonError, match=r"frames_000002-000004\.json and frames_000001-000002\.json "
                                         r"overlap on frame 2"):
        shot.combine(chunks)


def _scene_counts() -> tuple:
    return (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.collections),
            len(bpy.data.materials), len(bpy.data.node_groups), len(bpy.data.cameras))


@pytest.mark.parametrize("case,needle", [
    ("missing", "movie file not found"),
    ("range", "outside the frames the strip shows"),
    ("zero", "zero frames"),
    ("codec", "unsupported video codec"),
    ("short", "outside the clip"),
    ("text", "choose a movie or image strip"),
])
def test_bad_input_is_one_line_and_builds_nothing(bpy_fresh, clip, tmp_path, case, needle):
    from tests.test_video import _unknown_codec_clip, _zero_frame_clip
    scene = bpy.context.scene
    kwargs = {}
    strip = add_movie(scene, clip, frame_start=1)
    if case == "missing":
        os.remove(clip)
    elif case == "range":
        kwargs = {"frame_start": 3, "frame_end": 20}
    elif case in ("zero", "codec", "short"):
        # Blender could read the strip when it was added; the file on disk is now bad.
        bad = {"zero": lambda: _zero_frame_clip(tmp_path / "z.mkv"),
               "codec": lambda: _unknown_codec_clip(tmp_path),
               "short": lambda: make_clip(tmp_path / "short.mkv", n=3)}[case]()
        os.replace(bad, clip)
    elif case == "text":
        strip = _strips(scene).new_effect("col", "COLOR", 2, frame_start=1, length=5) \
            if hasattr(_strips(scene), "new_effect") else None
        if strip is None:
            pytest.skip("no effect strips in this Blender")
    before = _scene_counts()
    runner = FakeRunner()
    with pytest.raises(AddonError) as err:
        uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(tmp_path / "c"), **kwargs)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg, msg
    assert _scene_counts() == before
    assert not list((tmp_path / "c").glob("*.pc2"))


def test_operator_registers_and_reports_a_bad_strip(bpy_fresh, clip, tmp_path):
    from unik3d_blender.ui import strip_ops as ui
    ui.register()
    try:
        scene = bpy.context.scene
        assert hasattr(bpy.ops.unik3d, "reconstruct_strip")
        # No active strip: poll refuses.
        assert not bpy.ops.unik3d.reconstruct_strip.poll()
        strip = add_movie(scene, clip, frame_start=1)
        scene.sequence_editor.active_strip = strip
        assert bpy.ops.unik3d.reconstruct_strip.poll()
        os.remove(clip)
        before = _scene_counts()
        # In the bpy module an operator's error report surfaces as RuntimeError.
        with pytest.raises(RuntimeError, match="movie file not found"):
            bpy.ops.unik3d.reconstruct_strip(cache_dir=str(tmp_path / "c"))
        assert _scene_counts() == before
    finally:
        ui.unregister()
    assert not hasattr(bpy.types, "UNIK3D_OT_reconstruct_strip")


def _cli(args: list[str], cwd: Path, module: str = "unik3d_blender.cli.video") -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args,needle", [
    (["nope.mp4", "--frames", "1-4"], "video file not found"),
    (["{clip}", "--frames", "4-20"], "outside the clip"),
    (["{clip}", "--frames", "5-2"], "expected 1 <= A <= B"),
    (["{clip}", "--frames", "x"], "expected A-B"),
    (["--combine", "{tmp}/none"], "cache folder not found"),
    (["{clip}", "--frames", "1-3", "--step", "0"], "frame step must be a whole number of frames ≥ 1, got 0"),
    (["{clip}", "--frames", "1-3", "--fuse", "0"], "fuse: every 0: must be 1 or more"),
    (["{clip}", "--frames", "1-3", "--fuse-mesh"], "--fuse-mesh needs --fuse EVERY"),
    (["{clip}", "--frames", "1-3", "--fuse", "1", "--fuse-voxel", "-1"], "voxel size -1.0 must be more"),
    (["{clip}", "--frames", "1-3", "--fuse", "1", "--fuse-ply", "{tmp}/no/f.ply"], "does not exist"),
])
@pytest.mark.parametrize("module", ["unik3d_blender.cli.video", "unik3d_blender"])
def test_cli_bad_input_one_line_no_output(clip, tmp_path, args, needle, module):
    args = [a.format(clip=clip, tmp=tmp_path) for a in args]
    out = tmp_path / "shot.blend"
    res = _cli([*args, "-o", str(out)], tmp_path, module)
    assert res.returncode == 2, res.stderr
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], res.stderr
    assert not out.exists()


def test_cli_with_the_real_worker_and_fixture_weights(clip, tmp_path, fixture_checkpoint):
    """The real worker process on the fixture network: two chunks, combined; each frame equals a
    direct `predict` of that video frame."""
    pytest.importorskip("torch")
    weights = str(fixture_checkpoint("vits"))
    cache = tmp_path / "cache"
    for rng, name in (("2", "a"), ("3", "b")):  # two one-frame chunks keep the CPU time low
        res = _cli([str(clip), "--frames", rng, "--weights", weights, "--resolution-level", "0",
                    "--cache", str(cache), "-o", str(tmp_path / f"{name}.blend")], tmp_path)
        assert res.returncode == 0, res.stderr
        assert "DEMO model" not in res.stderr  # explicit weights: no demo warning
    res = _cli(["--combine", str(cache), "-o", str(tmp_path / "shot.blend")], tmp_path)
    assert res.returncode == 0, res.stderr
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end) == (2, 3)
    import model
    predictor = model.load(weights, device="cpu")
    mesh = next(o for o in bpy.data.objects if o.get("unik3d_video_cache"))
    grid = Grid(64, 48, 1)
    for t in (2, 3):
        ref = predictor.predict(frame_image(t), resolution_level=0)
        np.testing.assert_allclose(evaluated_positions(mesh, scene, t), grid.positions(ref["points"]),
                                   rtol=1e-4, atol=1e-4)


def test_cli_says_when_the_demo_model_was_used(clip, tmp_path):
    """Without --weights the shot runs on the bundled demo model, and the end message says so."""
    pytest.importorskip("torch")
    if not (ROOT / "model" / "weights_demo" / "model.safetensors").is_file():
        pytest.skip("no bundled demo model")
    res = _cli([str(clip), "--frames", "1", "--resolution-level", "0",
                "-o", str(tmp_path / "shot.blend")], tmp_path)
    assert res.returncode == 0, res.stderr
    assert "DEMO model" in res.stderr and "official UniK3D checkpoint" in res.stderr


def test_modal_run_cancels_by_killing_the_worker_and_resumes(bpy_fresh, tmp_path, fixture_checkpoint):
    """What the operator's timer drives, on the real worker: non-blocking steps, ESC kills the
    worker process (not waiting for the frame in flight), the frames done stay, a new run resumes."""
    pytest.importorskip("torch")
    import time as _time
    from unik3d_blender.ui.strip_run import StripRun
    from unik3d_blender.worker.protocol import LoadSettings
    clip = make_clip(tmp_path / "plate.mkv", n=3)
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    cache = tmp_path / "c"
    weights = str(fixture_checkpoint("vits"))
    job = uvideo.make_strip_job(strip, scene, cache_dir=str(cache), resolution_level=0)
    run = StripRun(job, sys.executable, LoadSettings(weights))
    assert run.start() is False
    deadline = _time.monotonic() + 240
    while job.done < 1:
        assert not run.step(), run.error
        assert _time.monotonic() < deadline, "no frame from the worker"
        _time.sleep(0.05)
    proc = run.worker.proc
    run.cancel()
    assert proc.poll() is not None  # the worker process is gone
    assert run.stage == "cancelled" and 1 <= job.done < 3
    pc2_path = cache / "frames_000001-000003.pc2"
    done_first = pc2.read_header(pc2_path)["samples"]
    prefix = pc2_path.read_bytes()[pc2.HEADER_SIZE:]
    assert done_first == job.done

    job2 = uvideo.make_strip_job(strip, scene, cache_dir=str(cache), resolution_level=0)
    run2 = StripRun(job2, sys.executable, LoadSettings(weights))
    run2.start()
    assert job2.request()["frames"] == [1, 2, 3][done_first:]
    while not run2.step():
        assert _time.monotonic() < deadline + 240
        _time.sleep(0.05)
    assert run2.stage == "done" and job2.done == 3
    data = pc2_path.read_bytes()[pc2.HEADER_SIZE:]
    assert data[: len(prefix)] == prefix and pc2.read_header(pc2_path)["samples"] == 3
    assert len([c for c in bpy.data.collections if c.get("unik3d_video_cache")]) == 1
    from unik3d_blender.worker import client as worker_client
    worker_client.shutdown_all()


_BLENDER42_SCRIPT = r'''
import json, os, sys
sys.path.insert(0, sys.argv[1])
import numpy as np, bpy
from unik3d_blender import video as uv
from unik3d_blender.video.grid import Grid
tmp = sys.argv[2]
os.makedirs(tmp + "/seq", exist_ok=True)

def img(k, w=64, h=48):
    a = np.zeros((h, w, 3), np.uint8)
    a[..., 0] = 20 * k; a[..., 1] = 255 - 20 * k; a[:, : w // 2, 2] = 200
    return a

for k in range(1, 6):  # PNGs written by Blender itself: this venv has no PIL or PyAV
    im = bpy.data.images.new(f"i{k}", 64, 48)
    px = np.ones((48, 64, 4), np.float32); px[..., :3] = img(k)[::-1] / 255.0
    im.pixels.foreach_set(px.ravel()); im.filepath_raw = f"{tmp}/seq/p_{k:04d}.png"
    im.file_format = "PNG"; im.save()
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
editor = scene.sequence_editor_create()
assert not hasattr(editor, "strips")  # 4.2 names it `sequences`
strip = editor.sequences.new_image("seq", f"{tmp}/seq/p_0001.png", 1, frame_start=5)
for k in range(2, 6):
    strip.elements.append(f"p_{k:04d}.png")
strip.frame_offset_start = 1  # shows 6..9 = files 2..5

def fake(v):
    a = img(v); h, w = a.shape[:2]; f = w * (0.8 + a[..., 0].mean() / 1000)
    u, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = np.stack([(u - w / 2) / f, (vv - h / 2) / f, np.ones_like(u)], -1)
    r = (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)
    dist = (1 + a[..., 0] / 100 + a[..., 2] / 400).astype(np.float32)
    return r * dist[..., None], r

def runner(req, on_event):
    os.makedirs(req["out_dir"], exist_ok=True)
    for i, v in enumerate(req["frames"]):
        p, r = fake(v)
        np.savez(f"{req['out_dir']}/frame_{v:06d}.npz", points=p, rays=r, frame=np.int64(v))
        on_event({"event": "frame", "frame": v, "done": i + 1, "total": len(req["frames"])})
    return {"ok": True}

res = uv.reconstruct_strip(strip, scene, runner=runner, cache_dir=tmp + "/c")
assert res["done"] == 4, res
mesh = res["objects"]["mesh"]
g = Grid(64, 48, 1)
for t in range(6, 10):
    scene.frame_set(t)
    dg = bpy.context.evaluated_depsgraph_get()
    me = mesh.evaluated_get(dg).data
    co = np.zeros(len(me.vertices) * 3, np.float32); me.vertices.foreach_get("co", co)
    err = float(np.abs(co.reshape(-1, 3) - g.positions(fake(t - 4)[0])).max())
    assert err < 1e-6, (t, err)
kinds = sorted(i.object.type for i in dg.object_instances if i.is_instance)
assert kinds == ["POINTCLOUD"], kinds
print("RESULT " + json.dumps({"version": bpy.app.version_string}))
'''


def test_blender_42_image_sequence_shot(tmp_path, run42):
    """Blender 4.2 LTS (`.venv42`, scripts/setup42.sh): `sequences` API, GN point cloud, exact."""
    assert run42(_BLENDER42_SCRIPT, str(tmp_path / "w"))["version"].startswith("4.2")


def test_default_cache_sits_next_to_the_saved_blend(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    with pytest.raises(AddonError, match="save the .blend first"):
        uvideo.reconstruct_strip(strip, scene, runner=FakeRunner())
    (tmp_path / "proj").mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "proj" / "edit.blend"))
    summary = uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(), frame_end=3)
    assert Path(summary["cache"]) == tmp_path / "proj" / "edit_unik3d" / "plate" / "frames_000001-000003.pc2"
    mesh = summary["objects"]["mesh"]
    assert mesh.modifiers["UniK3D Mesh Cache"].filepath == "//edit_unik3d/plate/frames_000001-000003.pc2"
    np.testing.assert_allclose(evaluated_positions(mesh, scene, 2), expected_positions(2), atol=1e-6)
    # New settings on the same range start over, into the same objects, with the new timing.
    summary = uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(), frame_end=3, step=2)
    assert summary["objects"]["mesh"] == mesh and summary["total"] == 2
    np.testing.assert_allclose(evaluated_positions(mesh, scene, 3), expected_positions(3), atol=1e-6)
    assert len([c for c in bpy.data.collections if c.get("unik3d_video_cache")]) == 1


def test_changed_settings_never_reuse_old_worker_outputs(bpy_fresh, clip, tmp_path):
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    cache = tmp_path / "c"
    with pytest.raises(shot.Cancelled):
        uvideo.reconstruct_strip(strip, scene, runner=FakeRunner(cancel_after=1), cache_dir=str(cache),
                                 frame_end=4)
    job = uvideo.make_strip_job(strip, scene, cache_dir=str(cache), frame_end=4)
    # A frame the worker finished but Blender never ingested, from other settings.
    np.savez(job.npz_dir / "frame_000003.npz", points=np.zeros((48, 64, 3), np.float32),
             frame=np.int64(3))
    runner = FakeRunner()
    uvideo.reconstruct_strip(strip, scene, runner=runner, cache_dir=str(cache), frame_end=4,
                             max_vertices=50_000)  # other settings: start over
    assert runner.computed_frames() == [1, 2, 3, 4]
    mesh = next(o for o in bpy.data.objects if o.get("unik3d_video_cache"))
    np.testing.assert_allclose(evaluated_positions(mesh, scene, 3), expected_positions(3), atol=1e-6)
    # Other weights: another work folder, so nothing is shared either.
    other = uvideo.make_strip_job(strip, scene, cache_dir=str(cache), frame_end=4, model_key="/w/b.pt")
    assert other.npz_dir != job.npz_dir
