"""The Flamenco 3 job type (unik3d_blender/farm/unik3d_shot.js), compiled in Node by
tests/flamenco_harness.js with the job-compiler globals Flamenco documents: its settings, the
tasks it authors (Lens, one Infer per frameChunker chunk, Build after all of them), the
JavaScript subset Flamenco's engine runs, and its refusals. Executing the compiled job is in
test_farm_shot.py."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "unik3d_blender" / "farm" / "unik3d_shot.js"
HARNESS = ROOT / "tests" / "flamenco_harness.js"
NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(NODE is None, reason="Node.js is not installed")


def settings(tmp_path: Path, **kw) -> dict:
    base = {"video": "/shots/plate.mov", "frames": "1-8", "chunk_size": 3, "cache_dir": "/shots/cache",
            "output_blend": "/shots/out/shot.blend", "runtime_python": "/opt/unik3d/env/bin/python",
            "extension_dir": "/studio/unik3d"}
    base.update(kw)
    return base


def compile_job(tmp_path: Path, script: Path = SCRIPT, **kw) -> subprocess.CompletedProcess:
    path = tmp_path / "settings.json"
    path.write_text(json.dumps(settings(tmp_path, **kw)))
    return subprocess.run([NODE, str(HARNESS), str(script), str(path)], capture_output=True, text=True, timeout=60)


def tasks(tmp_path: Path, **kw) -> list[dict]:
    res = compile_job(tmp_path, **kw)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)["tasks"]


def test_infer_tasks_follow_frame_chunker_and_build_waits_for_all(tmp_path):
    got = tasks(tmp_path)
    assert [t["name"] for t in got] == ["unik3d-infer-1-3", "unik3d-infer-4-6", "unik3d-infer-7,8", "unik3d-build"]
    assert [t["type"] for t in got] == ["unik3d", "unik3d", "unik3d", "blender"]
    assert got[-1]["dependencies"] == [t["name"] for t in got[:3]]
    launcher = "/studio/unik3d/unik3d_blender/farm/launch.py"
    infer = got[2]["commands"][0]
    assert infer["name"] == "exec" and infer["parameters"]["exe"] == "/opt/unik3d/env/bin/python"
    assert infer["parameters"]["args"] == [launcher, "model", "frames", "/shots/plate.mov", "--frames", "7,8",
                                           "--out", "/shots/cache", "--resolution-level", "9", "--device", "cuda",
                                           "--precision", "exact"]
    build = got[-1]["commands"][0]["parameters"]
    assert build["exe"] == "{blender}"   # the Manager's variable for each worker's Blender
    assert build["args"] == ["-b", "--factory-startup", "--python-exit-code", "1", "--python", launcher, "--",
                             "unik3d_blender", "/shots/plate.mov", "--from-predictions", "/shots/cache",
                             "--frames", "1-8", "--stabilise", "off", "-o", "/shots/out/shot.blend"]


def test_a_locked_lens_is_one_task_before_the_chunks(tmp_path):
    got = tasks(tmp_path, lock_lens=True, lens_samples=4, weights="/w/vitl.safetensors", fuse_every=2,
                fuse_mesh=True, tracked_blend="/shots/track.blend", along_camera="Cam", build_with="python",
                blender_cmd="/opt/py/bin/python", chunk_size=5)
    lens, *infers, build = got
    assert lens["name"] == "unik3d-lens" and lens["dependencies"] == []
    assert "--lens-only" in lens["commands"][0]["parameters"]["args"]
    assert [t["dependencies"] for t in infers] == [["unik3d-lens"], ["unik3d-lens"]]
    args = infers[0]["commands"][0]["parameters"]["args"]
    assert args[args.index("--weights") + 1] == "/w/vitl.safetensors"
    assert args[-5:] == ["--lock-lens", "--lens-frames", "1-8", "--lens-samples", "4"]
    build_args = build["commands"][0]["parameters"]["args"]
    assert build_args[:2] == ["/studio/unik3d/unik3d_blender/farm/launch.py", "unik3d_blender"]
    assert build_args[build_args.index("--open") + 1] == "/shots/track.blend"
    assert build_args[build_args.index("--fuse") + 1] == "2" and "--fuse-mesh" in build_args
    assert build_args[build_args.index("--along-camera") + 1] == "Cam"


@pytest.mark.parametrize("change,needle", [
    ({"frames": "1-3,7-9"}, "a shot is one run of frames"),
    ({"chunk_size": 0}, "chunk_size 0"),
    ({"along_camera": "Cam"}, "along_camera needs tracked_blend"),
    ({"precision": "half"}, 'setting "precision" must be one of'),
    ({"runtime_python": ""}, 'setting "runtime_python" is required'),
])
def test_bad_settings_are_refused_when_the_job_compiles(tmp_path, change, needle):
    res = compile_job(tmp_path, **change)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr


@pytest.mark.parametrize("snippet,what", [
    ("async function later() {}", "async functions"),
    ("const fs = require('fs');", "require()"),
    ("import x from 'y';", "ES modules"),
    ("console.log(1);", "Node's own objects"),
])
def test_the_harness_refuses_javascript_flamencos_engine_does_not_run(tmp_path, snippet, what):
    """The guard that keeps unik3d_shot.js to what goja runs, shown to bite."""
    bad = tmp_path / "bad.js"
    bad.write_text(SCRIPT.read_text() + "\n" + snippet + "\n")
    res = compile_job(tmp_path, script=bad)
    assert res.returncode == 2 and what in res.stderr, res.stderr
    assert compile_job(tmp_path).returncode == 0   # the shipped script passes it


def test_frame_chunker_cuts_fixed_chunks_and_merges_runs_as_flamenco(tmp_path):
    got = tasks(tmp_path, frames="1-10", chunk_size=4)
    assert [t["name"] for t in got[:-1]] == ["unik3d-infer-1-4", "unik3d-infer-5-8", "unik3d-infer-9,10"]
    one = tasks(tmp_path, frames="7", chunk_size=4)
    assert [t["name"] for t in one] == ["unik3d-infer-7", "unik3d-build"]
