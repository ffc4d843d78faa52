"""A shot on a farm, end to end, on a clip from `python -m synth clips` with the bundled model at
resolution level 0: the OpenJD bundle run by the real openjd-cli (all at once, three Infer tasks
at the same time, a failing task, a killed task) and the Flamenco job type run by the Node
harness each give a .blend whose shot equals a single-machine run frame for frame; a folder of
ground-truth per-frame files builds a shot along the true camera that lies on the true scene;
bad folders and bad farm options get one line and build nothing."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from tests.farm_helpers import kill_tree, run_openjd, values_arg  # noqa: E402
from tests.test_video_blender import evaluated_positions  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
HARNESS = ROOT / "tests" / "flamenco_harness.js"
JOB_TYPE = ROOT / "unik3d_blender" / "farm" / "unik3d_shot.js"
N = 6
LEVEL = ["--resolution-level", "0"]


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "unik3d_blender", *map(str, args)], cwd=cwd or ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


def one_line(res: subprocess.CompletedProcess) -> str:
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    return lines[0]


def shot_of(blend: Path) -> dict:
    """Per frame, the shot's mesh positions as Blender evaluates them, and the camera's lens."""
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    scene = bpy.context.scene
    mesh = next(o for o in bpy.data.objects if o.get("unik3d_video_cache"))
    cam = next(o for o in bpy.data.objects if o.type == "CAMERA")
    out = {}
    for t in range(scene.frame_start, scene.frame_end + 1):
        pos = evaluated_positions(mesh, scene, t)
        out[t] = (pos, float(cam.data.lens))
    return out


def assert_same_shot(a: dict, b: dict) -> None:
    assert list(a) == list(b) == list(range(1, N + 1))
    for t in a:
        np.testing.assert_allclose(a[t][0], b[t][0], rtol=0, atol=1e-6, err_msg=f"frame {t}")
        assert a[t][1] == pytest.approx(b[t][1], abs=1e-6), t


@pytest.fixture(scope="module")
def clip_folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("farm_clips")
    res = subprocess.run([sys.executable, "-m", "synth", "clips", "--out", str(out), "--count", "1", "--seed", "3",
                          "--frames", str(N), "--size", "64x48", "--layout", "room", "--threads", "1"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return out / "clip_000000"


@pytest.fixture(scope="module")
def clip(clip_folder) -> Path:
    return clip_folder / "clip.mkv"


@pytest.fixture(scope="module")
def single(clip, tmp_path_factory) -> dict:
    """The shot made on one machine: the add-on's worker on every frame, then the build."""
    tmp = tmp_path_factory.mktemp("single")
    res = cli(clip, "--frames", f"1-{N}", *LEVEL, "--cache", tmp / "cache", "-o", tmp / "single.blend")
    assert res.returncode == 0, res.stderr
    return shot_of(tmp / "single.blend")


@pytest.fixture(scope="module")
def bundle(clip, tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("bundle")
    res = cli("--farm-bundle", tmp / "job", clip, "--frames", f"1-{N}", "--chunk-size", "2", *LEVEL,
              "--python", sys.executable, "--cache", tmp / "cache", "-o", tmp / "out" / "farm.blend")
    assert res.returncode == 0, res.stderr
    return tmp / "job"


def clip_path(bundle: Path) -> str:
    import yaml
    return yaml.safe_load((bundle / "openjd_parameters.yaml").read_text())["Video"]


def test_model_frames_asks_for_what_a_strip_run_asks_the_worker_for(clip, tmp_path):
    """The files are the same because the request is: the keys a shot asks its worker for."""
    from model import frames_cli
    from unik3d_blender.video import shot, strip
    job = shot.ShotJob(strip.from_video_file(str(clip), N), [1, 2], [1, 2], tmp_path)
    request = job.request()
    assert request["keys"] == list(frames_cli.KEYS) and request["cmd"] == "predict_frames"


def where(bundle: Path, tmp: Path) -> list[str]:
    """Values that point this run's cache and output at a fresh folder."""
    return [*values_arg(bundle), "-p", f"CacheDir={tmp / 'cache'}", "-p", f"OutputBlend={tmp / 'out' / 'farm.blend'}"]


def test_the_bundle_run_by_openjd_equals_the_single_machine_shot(bundle, single, tmp_path):
    res = run_openjd("run", bundle / "template.yaml", *where(bundle, tmp_path), "--step", "Build",
                     "--run-dependencies", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-4000:]
    assert res.stdout.count("frames predicted") == 3 and "Chunks run: 4" in res.stdout   # 3 Infer, 1 Build
    assert_same_shot(shot_of(tmp_path / "out" / "farm.blend"), single)


def test_three_infer_tasks_at_once_on_one_cache_then_build(bundle, single, tmp_path):
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    from tests.farm_helpers import openjd
    procs = [subprocess.Popen([openjd(), "run", str(bundle / "template.yaml"), *where(bundle, tmp_path),
                               "--step", "Infer", "-tp", f"Chunk={chunk}"], cwd=tmp_path, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for chunk in ("1-2", "3-4", "5-6")]
    for p in procs:
        out, _ = p.communicate(timeout=600)
        assert p.returncode == 0, out[-3000:]
    assert len(list((tmp_path / "cache").glob("frame_*.npz"))) == N
    res = run_openjd("run", bundle / "template.yaml", *where(bundle, tmp_path), "--step", "Build", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-4000:]
    assert_same_shot(shot_of(tmp_path / "out" / "farm.blend"), single)


def test_a_failing_task_stops_the_job_and_no_blend_is_written(bundle, tmp_path):
    """Frames past the clip's end: the last chunk fails with one line, openjd stops the job with
    a non-zero status, and Build never runs on the partial cache."""
    res = run_openjd("run", bundle / "template.yaml", *where(bundle, tmp_path), "-p", f"Frames=1-{N + 1}",
                     "--step", "Build", "--run-dependencies", cwd=tmp_path)
    assert res.returncode != 0
    errors = [line.split("\t", 1)[1] for line in res.stdout.splitlines() if "\terror: " in line]
    assert errors == [f"error: {clip_path(bundle)}: frames 7-7 are outside the clip (it has {N} frames, 1-{N})"]
    assert not (tmp_path / "out" / "farm.blend").exists()
    assert "unik3d video" not in res.stdout   # the Build command never started


def test_a_killed_task_resumes_and_the_shot_is_unchanged(tmp_path):
    """A 30-frame chunk killed mid-way (its whole process group, as a farm kills a preempted
    task), run again: it resumes from the frames written, and Build equals a single run."""
    from synth.tracked_shot import make_clip
    from tests.farm_helpers import openjd
    long = make_clip(tmp_path / "long.mkv", n=30)
    res = cli("--farm-bundle", tmp_path / "job", long, "--frames", "1-30", "--chunk-size", "30", *LEVEL,
              "--python", sys.executable, "--cache", tmp_path / "cache", "-o", tmp_path / "out" / "farm.blend")
    assert res.returncode == 0, res.stderr
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    args = [openjd(), "run", str(tmp_path / "job" / "template.yaml"), *values_arg(tmp_path / "job"), "--step", "Infer"]
    proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list((tmp_path / "cache").glob("frame_*.npz")):
        assert proc.poll() is None and time.monotonic() < deadline, "no frame before the kill"
        time.sleep(0.01)
    kill_tree(proc.pid)
    proc.wait()
    done = len(list((tmp_path / "cache").glob("frame_*.npz")))
    assert 1 <= done < 30, done
    again = run_openjd("run", tmp_path / "job" / "template.yaml", *values_arg(tmp_path / "job"), "--step", "Build",
                       "--run-dependencies", cwd=tmp_path)
    assert again.returncode == 0, again.stdout[-4000:]
    assert f"{30 - done} frames predicted, {done} already there" in again.stdout
    ref = cli(long, "--frames", "1-30", *LEVEL, "--cache", tmp_path / "ref", "-o", tmp_path / "single.blend")
    assert ref.returncode == 0, ref.stderr
    a, b = shot_of(tmp_path / "out" / "farm.blend"), shot_of(tmp_path / "single.blend")
    assert list(a) == list(b) == list(range(1, 31))
    for t in a:
        np.testing.assert_allclose(a[t][0], b[t][0], rtol=0, atol=1e-6)


FAKE_BLENDER = """#!{python}
# Stands in for Blender's executable as the Build step calls it: `blender -b --factory-startup
# --python-exit-code N --python SCRIPT -- ARGS` runs SCRIPT with Blender's sys.argv (all of its
# arguments) in a Python that has bpy, without PYTHONPATH (Blender's Python ignores it); a
# SystemExit ends it with its code, any other exception with N.
import os, runpy, sys
argv = sys.argv[1:]
assert argv[:2] == ["-b", "--factory-startup"], argv
code = int(argv[argv.index("--python-exit-code") + 1])
script = argv[argv.index("--python") + 1]
for entry in os.environ.get("PYTHONPATH", "").split(os.pathsep):
    while entry and entry in sys.path:
        sys.path.remove(entry)
with open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "blender.log"), "a") as log:
    log.write(" ".join(argv) + "\\n")
sys.argv = ["blender", *argv]
try:
    runpy.run_path(script, run_name="__main__")
except SystemExit:
    raise
except BaseException:
    sys.exit(code)
"""


def test_the_build_step_runs_in_blenders_own_executable(clip, single, tmp_path):
    """--farm-blender: the Build step as Blender's executable runs it (through farm/launch.py,
    the extension found without PYTHONPATH); the shot equals the single-machine one."""
    blender = tmp_path / "blender"
    blender.write_text(FAKE_BLENDER.format(python=sys.executable))
    blender.chmod(0o755)
    res = cli("--farm-bundle", tmp_path / "job", clip, "--frames", f"1-{N}", "--chunk-size", "3", *LEVEL,
              "--python", sys.executable, "--farm-blender", blender, "--cache", tmp_path / "cache",
              "-o", tmp_path / "out" / "farm.blend")
    assert res.returncode == 0, res.stderr
    ran = run_openjd("run", tmp_path / "job" / "template.yaml", *values_arg(tmp_path / "job"), "--step", "Build",
                     "--run-dependencies", cwd=tmp_path)
    assert ran.returncode == 0, ran.stdout[-4000:]
    calls = (tmp_path / "blender.log").read_text().splitlines()
    assert len(calls) == 1 and "unik3d_blender/farm/launch.py -- unik3d_blender " in calls[0]
    assert_same_shot(shot_of(tmp_path / "out" / "farm.blend"), single)


def _flamenco(tmp_path: Path, clip: Path, **kw) -> subprocess.CompletedProcess:
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed")
    settings = {"video": str(clip), "frames": f"1-{N}", "chunk_size": 2, "cache_dir": str(tmp_path / "cache"),
                "output_blend": str(tmp_path / "out" / "flamenco.blend"), "resolution_level": 0, "device": "cpu",
                "runtime_python": sys.executable, "extension_dir": str(ROOT), "blender_cmd": sys.executable,
                "build_with": "python"}
    settings.update(kw)
    (tmp_path / "settings.json").write_text(json.dumps(settings))
    return subprocess.run([node, str(HARNESS), str(JOB_TYPE), str(tmp_path / "settings.json"), "--run",
                           "--parallel", "2"], capture_output=True, text=True, timeout=900)


def test_the_flamenco_job_run_in_node_equals_the_single_machine_shot(clip, single, tmp_path):
    res = _flamenco(tmp_path, clip)
    out = json.loads(res.stdout)
    assert res.returncode == 0 and out["ok"], json.dumps(out.get("results"), indent=1)[-4000:]
    results = {r["name"]: r for r in out["results"]}
    infers = [r for n, r in results.items() if n.startswith("unik3d-infer")]
    assert len(infers) == 3
    # Two at a time: some two Infer tasks overlapped, and Build started after every Infer ended.
    assert any(a["started"] < b["ended"] and b["started"] < a["ended"]
               for i, a in enumerate(infers) for b in infers[i + 1:])
    assert results["unik3d-build"]["started"] >= max(r["ended"] for r in infers)
    assert_same_shot(shot_of(tmp_path / "out" / "flamenco.blend"), single)


def test_a_failing_flamenco_task_cancels_the_build(clip, tmp_path):
    res = _flamenco(tmp_path, clip, frames=f"1-{N + 1}")
    out = json.loads(res.stdout)
    assert res.returncode == 1 and not out["ok"]
    status = {r["name"]: r["status"] for r in out["results"]}
    assert "failed" in status.values() and status["unik3d-build"] == "cancelled"
    assert not (tmp_path / "out" / "flamenco.blend").exists()


def _ground_truth_folder(clip_folder: Path, dest: Path, frames=range(1, N + 1)) -> Path:
    """The clip's ground truth as per-frame prediction files: rays, distance (NaN off the
    surfaces), the frame's pixels."""
    from PIL import Image
    dest.mkdir(parents=True, exist_ok=True)
    for v in frames:
        with np.load(clip_folder / f"{v:06d}.npz") as gt:
            distance = np.where(gt["mask"], gt["distance"], np.nan).astype(np.float32)
            rays = gt["rays"].astype(np.float32)
        image = np.asarray(Image.open(clip_folder / f"{v:06d}.png").convert("RGB"))
        np.savez(dest / f"frame_{v:06d}.npz", rays=rays, distance=distance, image=image, frame=np.int64(v))
    return dest


def _tracked_blend(clip_folder: Path, path: Path) -> Path:
    """A .blend with a camera keyed on the clip's true path, as a tracker would leave it."""
    from synth.clips import keyed_camera
    bpy.ops.wm.read_homefile(use_empty=True)
    keyed_camera(bpy.context.scene, json.loads((clip_folder / "camera_path.json").read_text()))
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    return path


def test_ground_truth_predictions_along_the_true_camera_lie_on_the_true_scene(clip_folder, tmp_path):
    """Per-frame files made by another tool (here the clip's ground truth) become a shot along
    the tracked camera; its fused cloud lies on the scene (accuracy) and covers it (completeness)."""
    from scipy.spatial import cKDTree
    folder = _ground_truth_folder(clip_folder, tmp_path / "gt")
    tracked = _tracked_blend(clip_folder, tmp_path / "tracked.blend")
    voxel = 0.05
    res = cli(clip_folder / "clip.mkv", "--from-predictions", folder, "--open", tracked, "--along-camera", "Tracked",
              "--fuse", "1", "--fuse-voxel", str(voxel), "-o", tmp_path / "shot.blend")
    assert res.returncode == 0, res.stderr
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "shot.blend"))
    fused = next(o for o in bpy.data.objects if o.get("unik3d_fused_voxel") and o.type != "CAMERA"
                 and not (o.type == "MESH" and len(o.data.polygons)))
    dg = bpy.context.evaluated_depsgraph_get()
    if fused.type == "POINTCLOUD":
        geom = fused.evaluated_get(dg).evaluated_geometry()
        pos = np.zeros(len(geom.pointcloud.points) * 3, np.float32)
        geom.pointcloud.attributes["position"].data.foreach_get("vector", pos)
    else:
        pos = np.zeros(len(fused.data.vertices) * 3, np.float32)
        fused.data.vertices.foreach_get("co", pos)
    m = np.array(fused.matrix_world)
    pos = pos.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
    with np.load(clip_folder / "scene_points.npz") as s:
        scene_points = s["points"]
    acc, _ = cKDTree(scene_points).query(pos)
    comp, _ = cKDTree(pos).query(scene_points)
    assert len(pos) > 200
    # As the shot checks (tests/test_shot_cloud.py): voxel means on the surfaces, the scene covered.
    assert np.median(acc) < 1e-3 and np.percentile(acc, 99) < voxel, (np.median(acc), np.percentile(acc, 99))
    assert np.mean(comp < voxel) > 0.98, np.mean(comp < voxel)


@pytest.mark.parametrize("case,needle", [
    ("missing", "frames 3-4 are missing (frame_000003.npz …); nothing was built"),
    ("wrong shape", "frame_000002.npz: key 'distance' has shape (48, 10), expected 48×64"),
    ("pickled", "frame_000002.npz: key 'meta' is a pickled (object) array"),
    ("mixed sizes", "frame_000002.npz: frame is 32×24, frame_000001.npz is 64×48"),
    ("network option", "--weights"),
])
def test_a_bad_predictions_folder_is_one_line_and_nothing_is_built(clip_folder, tmp_path, case, needle):
    folder = _ground_truth_folder(clip_folder, tmp_path / "gt")
    extra = []
    with np.load(folder / "frame_000002.npz") as d:
        rays, distance = d["rays"], d["distance"]
    if case == "missing":
        os.remove(folder / "frame_000003.npz")
        os.remove(folder / "frame_000004.npz")
    elif case == "wrong shape":
        np.savez(folder / "frame_000002.npz", rays=rays, distance=distance[:, :10])
    elif case == "pickled":
        np.savez(folder / "frame_000002.npz", rays=rays, distance=distance, meta=np.array([{"x": 1}], dtype=object))
    elif case == "mixed sizes":
        np.savez(folder / "frame_000002.npz", rays=rays[::2, ::2], distance=distance[::2, ::2])
    else:
        extra = ["--weights", str(tmp_path / "w.safetensors")]
    res = cli(clip_folder / "clip.mkv", "--from-predictions", folder, "--frames", f"1-{N}", *extra,
              "--cache", tmp_path / "shotcache", "-o", tmp_path / "shot.blend")
    assert needle in one_line(res)
    assert not (tmp_path / "shot.blend").exists() and not (tmp_path / "shotcache").exists()


@pytest.mark.parametrize("args,needle", [
    (["{clip}", "--frames", "1-9"], "outside the clip"),
    (["{clip}", "--frames", "1-2,5-6"], "frames 3-4 are missing"),
    (["{clip}", "--chunk-size", "0"], "--chunk-size 0"),
    (["{tmp}/none.mkv"], "video file not found"),
    (["{clip}", "--open", "{tmp}/none.blend"], "--open"),
    (["{clip}", "--fuse", "0"], "fuse: every 0"),
    (["{clip}", "--passes", "{tmp}"], "--passes: a farm job does not write it"),
])
def test_bad_farm_options_are_one_line_and_nothing_is_written(clip, tmp_path, args, needle):
    args = [a.format(clip=clip, tmp=tmp_path) for a in args]
    res = cli("--farm-bundle", tmp_path / "job", *args, "--python", sys.executable, "-o", tmp_path / "farm.blend")
    assert needle in one_line(res)
    assert not (tmp_path / "job").exists()
