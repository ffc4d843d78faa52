"""Write Farm Job (ui/farm_ops.py, in the strip panel): the active movie strip's shot as a job
bundle that runs as written — in Blender 5.0 and 4.2 LTS — with the strip's frames, the
preferences' model, and refusals in one line where the farm could not reproduce the shot."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import yaml

pytest.importorskip("av")
bpy = pytest.importorskip("bpy")

from synth.tracked_shot import make_clip  # noqa: E402
from tests.farm_helpers import run_openjd, values_arg  # noqa: E402
from tests.test_video_blender import add_movie  # noqa: E402


@pytest.fixture
def strip_scene(bpy_fresh, tmp_path):
    """A saved file with the 8-frame plate as the active strip at frame 1; the strip UI registered."""
    from unik3d_blender.ui import strip_ops
    clip = make_clip(tmp_path / "plate.mkv", n=8)
    scene = bpy.context.scene
    strip = add_movie(scene, clip, frame_start=1)
    scene.sequence_editor.active_strip = strip
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "edit.blend"))
    strip_ops.register()
    yield scene, strip, clip
    strip_ops.unregister()


def values(job: Path) -> dict:
    return yaml.safe_load((job / "openjd_parameters.yaml").read_text())


def test_the_strips_job_runs_as_written(strip_scene, tmp_path):
    scene, strip, clip = strip_scene
    assert bpy.ops.unik3d.write_farm_job.poll()
    job = tmp_path / "job"
    res = bpy.ops.unik3d.write_farm_job(directory=str(job), chunk_size=3, resolution_level=0, device="cpu",
                                        runtime_python=sys.executable)
    assert res == {"FINISHED"}
    v = values(job)
    assert v["Video"] == str(clip) and v["Frames"] == "1-8" and v["ChunkSize"] == 3 and v["Device"] == "cpu"
    assert v["OutputBlend"] == str(tmp_path / "plate_shot.blend")
    assert v["CacheDir"] == str(tmp_path / "plate_unik3d" / "predictions")
    assert v["BlenderPython"] == sys.executable   # the bpy module: no Blender executable to name
    assert run_openjd("check", job / "template.yaml").returncode == 0
    ran = run_openjd("run", job / "template.yaml", *values_arg(job), "--step", "Build", "--run-dependencies",
                     cwd=tmp_path)
    assert ran.returncode == 0, ran.stdout[-3000:]
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "plate_shot.blend"))
    shot = bpy.context.scene
    assert (shot.frame_start, shot.frame_end) == (1, 8)
    assert any(o.get("unik3d_video_cache") for o in bpy.data.objects)


def test_a_part_of_the_strip_and_its_step(strip_scene, tmp_path):
    scene, strip, clip = strip_scene
    strip.frame_start = 11     # timeline 11-18 shows video frames 1-8
    bpy.ops.wm.save_mainfile()
    assert bpy.ops.unik3d.write_farm_job(directory=str(tmp_path / "job"), use_strip_range=False, frame_start=13,
                                         frame_end=17, step=2, runtime_python=sys.executable) == {"FINISHED"}
    assert values(tmp_path / "job")["Frames"] == "3-7:2"


@pytest.mark.parametrize("case,needle", [
    ("offset along", "shows video frame N at timeline frame N+10"),
    ("unsaved", "save the .blend first"),
    ("outside", "outside the frames the strip shows"),
    ("not a bundle", "not empty and is not a UniK3D farm bundle"),
])
def test_a_job_the_farm_could_not_reproduce_is_refused(strip_scene, tmp_path, case, needle):
    scene, strip, clip = strip_scene
    kw = {"directory": str(tmp_path / "job"), "runtime_python": sys.executable}
    if case == "offset along":
        scene.collection.objects.link(bpy.data.objects.new("Tracked", bpy.data.cameras.new("Tracked")))
        strip.frame_start = 11
        bpy.ops.wm.save_mainfile()
        kw["along_camera"] = "Tracked"
    elif case == "unsaved":
        bpy.ops.wm.read_homefile(use_empty=True)
        s = bpy.context.scene
        s.sequence_editor_create().active_strip = add_movie(s, clip, frame_start=1)
    elif case == "outside":
        kw.update(use_strip_range=False, frame_start=5, frame_end=20)
    else:
        (tmp_path / "job").mkdir()
        (tmp_path / "job" / "notes.txt").write_text("mine")
    with pytest.raises(RuntimeError, match=re.escape(needle)):
        bpy.ops.unik3d.write_farm_job(**kw)
    assert not (tmp_path / "job" / "template.yaml").exists()


_BLENDER42 = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
import bpy
from unik3d_blender.ui import strip_ops
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
editor = scene.sequence_editor_create()
strip = editor.sequences.new_movie("plate", sys.argv[2], 1, 1)   # 4.2: sequences, not strips
editor.active_strip = strip
bpy.ops.wm.save_as_mainfile(filepath=sys.argv[3] + "/edit.blend")
strip_ops.register()
res = bpy.ops.unik3d.write_farm_job(directory=sys.argv[3] + "/job", chunk_size=4, runtime_python=sys.executable)
text = open(sys.argv[3] + "/job/openjd_parameters.yaml").read()
strip_ops.unregister()
print("RESULT " + json.dumps({"version": bpy.app.version_string, "res": sorted(res), "text": text}))
'''


def test_blender_42_writes_the_same_job(tmp_path, run42):
    clip = make_clip(tmp_path / "plate.mkv", n=8)
    out = run42(_BLENDER42, str(clip), str(tmp_path))
    assert out["version"].startswith("4.2") and out["res"] == ["FINISHED"]
    v = yaml.safe_load(out["text"])
    assert v["Frames"] == "1-8" and v["ChunkSize"] == 4 and v["Video"] == str(clip)
    assert v["BlenderPython"].endswith("python")   # the 4.2 bpy module's own interpreter
