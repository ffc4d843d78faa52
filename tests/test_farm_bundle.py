"""The Open Job Description bundle a shot becomes (unik3d_blender/farm/bundle.py), checked with
the real openjd-cli: the template validates, its files are the ones Deadline Cloud reads, its
Infer step cuts the frames as the engine does, and a chunk runs for real from the bundle's own
copy of the extension. The end-to-end runs with the Build step are in test_farm_shot.py."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
import yaml

from tests.farm_helpers import run_openjd, values_arg
from unik3d_blender.errors import AddonError
from unik3d_blender.farm import bundle as farm_bundle

PYTHON = sys.executable


def shot(tmp_path: Path, **kw) -> farm_bundle.FarmShot:
    video = kw.pop("video", None)
    if video is None:
        video = tmp_path / "plate.mkv"
        video.write_bytes(b"not decoded by the writer")
    fields = dict(video=str(video), frames=list(range(1, 131)), output=str(tmp_path / "out" / "shot.blend"),
                  cache_dir=str(tmp_path / "cache"), runtime_python=PYTHON, blender_python=PYTHON,
                  chunk_size=44, resolution_level=0)
    fields.update(kw)
    return farm_bundle.FarmShot(**fields)


def load(bundle: Path, name: str) -> dict:
    return yaml.safe_load((bundle / name).read_text())


VARIANTS = {
    "chunked": {},
    "range-step": {"task_chunking": False},
    "cuda-locked-lens-fused-along": {"device": "cuda", "lock_lens": True, "lens_samples": 7, "fuse": 2,
                                     "fuse_voxel": 0.05, "fuse_mesh": True, "along_camera": "Tracked",
                                     "stabilise": "scale", "outputs": ("mesh", "camera")},
    "blender-executable": {"blender_python": None, "blender": "/opt/blender/blender"},
}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_the_template_passes_openjd_check(tmp_path, variant):
    kw = dict(VARIANTS[variant])
    if "along_camera" in kw:
        kw["open_blend"] = str(tmp_path / "tracked.blend")
        Path(kw["open_blend"]).write_bytes(b"x")
        kw["weights"] = str(tmp_path / "w.safetensors")
        Path(kw["weights"]).write_bytes(b"x")
    template = farm_bundle.write_bundle(tmp_path / "job", shot(tmp_path, **kw))
    res = run_openjd("check", template)
    assert res.returncode == 0 and "passes validation checks" in res.stdout, res.stdout + res.stderr


def test_the_files_are_the_ones_deadline_reads(tmp_path):
    weights = tmp_path / "w.safetensors"
    weights.write_bytes(b"x")
    s = shot(tmp_path, device="cuda", lock_lens=True, weights=str(weights), command="python -m unik3d_blender ...")
    job = tmp_path / "job"
    farm_bundle.write_bundle(job, s)
    text = (job / "template.yaml").read_text()
    assert text.startswith(f"# {farm_bundle.MARKER}") and "python -m unik3d_blender ..." in text
    tpl = yaml.safe_load(text)
    assert tpl["specificationVersion"] == "jobtemplate-2023-09" and tpl["extensions"] == ["TASK_CHUNKING"]
    params = {p["name"]: p for p in tpl["parameterDefinitions"]}
    flows = {n: (p["objectType"], p["dataFlow"]) for n, p in params.items() if p["type"] == "PATH"}
    assert flows == {"Video": ("FILE", "IN"), "CacheDir": ("DIRECTORY", "INOUT"), "OutputBlend": ("FILE", "OUT"),
                     "ExtensionDir": ("DIRECTORY", "IN"), "Weights": ("FILE", "IN")}
    # OpenJD joins a PATH default to the bundle folder: only the bundle's own extension copy has one.
    assert [n for n, p in params.items() if p["type"] == "PATH" and "default" in p] == ["ExtensionDir"]
    assert params["ExtensionDir"]["default"] == "extension"
    assert (job / "extension" / "model" / "frames_cli.py").is_file()
    values = load(job, "parameter_values.yaml")["parameterValues"]
    assert [v["name"] for v in values] == list(params)
    assert {v["name"]: v["value"] for v in values} == load(job, "openjd_parameters.yaml")
    by_name = {v["name"]: v["value"] for v in values}
    assert by_name["Video"] == s.video and by_name["Frames"] == "1-130" and by_name["ChunkSize"] == 44
    assert by_name["ExtensionDir"] == str(job / "extension") and by_name["Weights"] == str(weights)
    steps = {st["name"]: st for st in tpl["steps"]}
    assert list(steps) == ["Lens", "Infer", "Build"]
    assert steps["Infer"]["dependencies"] == [{"dependsOn": "Lens"}]
    assert steps["Build"]["dependencies"] == [{"dependsOn": "Infer"}]
    gpu = {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}
    assert steps["Infer"]["hostRequirements"] == gpu and steps["Lens"]["hostRequirements"] == gpu
    assert "hostRequirements" not in steps["Build"]   # the build needs Blender, not a GPU
    assert tpl["jobEnvironments"][0]["variables"]["PYTHONPATH"] == "{{Param.ExtensionDir}}"
    refs = load(job, "asset_references.yaml")["assetReferences"]
    assert refs["inputs"]["filenames"] == [s.video, str(weights)]
    assert refs["inputs"]["directories"] == [str(job / "extension")]
    assert refs["outputs"]["directories"] == sorted([s.cache_dir, str(Path(s.output).parent)])
    # The copy carries what runs on the nodes, not the developer's files.
    copied = {p.relative_to(job / "extension").parts[0] for p in (job / "extension").rglob("*")}
    assert copied == set(farm_bundle.EXTENSION_PARTS) and not list((job / "extension").rglob("__pycache__"))
    assert "openjd run" in (job / "README.md").read_text()


def test_a_shared_extension_is_named_not_carried(tmp_path):
    """--farm-extension-dir: no copy in the bundle, and job attachments leave the folder where it is."""
    root = Path(__file__).resolve().parents[1]
    job = tmp_path / "job"
    farm_bundle.write_bundle(job, shot(tmp_path, extension_dir=str(root)))
    assert not (job / "extension").exists()
    params = {p["name"]: p for p in load(job, "template.yaml")["parameterDefinitions"]}
    assert params["ExtensionDir"]["dataFlow"] == "NONE" and "default" not in params["ExtensionDir"]
    assert load(job, "openjd_parameters.yaml")["ExtensionDir"] == str(root)
    assert load(job, "asset_references.yaml")["assetReferences"]["inputs"]["directories"] == []
    assert run_openjd("check", job / "template.yaml").returncode == 0


def test_a_cpu_job_asks_for_no_gpu_and_the_range_step_job_names_its_count(tmp_path):
    farm_bundle.write_bundle(tmp_path / "job", shot(tmp_path, task_chunking=False))
    tpl = load(tmp_path / "job", "template.yaml")
    assert "extensions" not in tpl
    infer = next(st for st in tpl["steps"] if st["name"] == "Infer")
    assert "hostRequirements" not in infer
    assert infer["parameterSpace"]["taskParameterDefinitions"] == [
        {"name": "ChunkStart", "type": "INT", "range": "1-{{Param.FrameCount}}:{{Param.ChunkSize}}"}]
    assert load(tmp_path / "job", "openjd_parameters.yaml")["FrameCount"] == 130


def _chunks(log: str, chunking: bool, frames: list[int]) -> list[list[int]]:
    """The frames each Infer task was given, read from the echoed command lines."""
    from model import frame_spec
    out = []
    for line in log.splitlines():
        if " frames " not in line or "--out" not in line:
            continue
        args = line.split()
        spec = args[args.index("--frames") + 1]
        if chunking:
            out.append(frame_spec.parse(spec))
        else:
            start = int(args[args.index("--chunk-start") + 1])
            size = int(args[args.index("--chunk-size") + 1])
            out.append(frame_spec.chunk(frame_spec.parse(spec), start, size, len(frames)))
    return out


@pytest.mark.parametrize("chunking", [True, False], ids=["TASK_CHUNKING", "range-step"])
@pytest.mark.parametrize("frames,size,sizes", [("1-130", 44, [44, 43, 43]), ("1-130", 150, [130]),
                                               ("3-3", 10, [1]), ("1-129:2", 20, [16, 16, 16, 17])])
def test_infer_tasks_get_the_chunks_the_engine_cuts(tmp_path, chunking, frames, size, sizes):
    """openjd runs the Infer step with an echo in place of the runtime: every frame of the shot
    goes to exactly one task, OpenJD balancing the chunks (1-44, 45-87, 88-130), the range-step
    cutting fixed ones."""
    from unik3d_blender.farm.frames import shot_frames
    listed, step = shot_frames(frames)
    job = tmp_path / "job"
    farm_bundle.write_bundle(job, shot(tmp_path, frames=listed, step=step, chunk_size=size,
                                       task_chunking=chunking))
    res = run_openjd("run", job / "template.yaml", *values_arg(job), "-p", "RuntimePython=echo",
                     "--step", "Infer", cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:]
    chunks = _chunks(res.stdout, chunking, listed)
    assert sorted(f for c in chunks for f in c) == listed
    assert sorted(len(c) for c in chunks) == sorted(sizes if chunking else
                                                    [min(size, len(listed) - k) for k in range(0, len(listed), size)])


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    pytest.importorskip("av")
    from synth.tracked_shot import make_clip
    return make_clip(tmp_path_factory.mktemp("bundle_clip") / "plate.mkv", n=8)


@pytest.mark.parametrize("chunking,task_param,want", [(True, "Chunk=3-5", [3, 4, 5]),
                                                      (False, "ChunkStart=4", [4, 5, 6])],
                         ids=["TASK_CHUNKING", "range-step"])
def test_an_infer_chunk_runs_from_the_bundle_as_written(tmp_path, clip, chunking, task_param, want):
    """One task of the Infer step, run by openjd as a node runs it: the runtime's interpreter with
    the bundle's own copy of the extension on PYTHONPATH, into the cache folder."""
    pytest.importorskip("torch")
    job = tmp_path / "job"
    farm_bundle.write_bundle(job, shot(tmp_path, video=clip, frames=list(range(1, 9)), chunk_size=3,
                                       task_chunking=chunking))
    res = run_openjd("run", job / "template.yaml", *values_arg(job), "--step", "Infer", "-tp", task_param,
                     cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:]
    assert sorted(p.name for p in (tmp_path / "cache").glob("frame_*.npz")) == [f"frame_{n:06d}.npz" for n in want]
    assert str(job / "extension") in res.stdout   # the bundle's copy ran, not this checkout


def test_the_bundle_folder_is_new_empty_or_ours(tmp_path):
    s = shot(tmp_path)
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(AddonError, match="not empty and is not a UniK3D farm bundle"):
        farm_bundle.write_bundle(other, s)
    assert [p.name for p in other.iterdir()] == ["notes.txt"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(AddonError, match="is a file"):
        farm_bundle.write_bundle(tmp_path / "file", s)
    with pytest.raises(AddonError, match="does not exist"):
        farm_bundle.write_bundle(tmp_path / "no" / "job", s)
    for place in ("/proc", "/sys"):    # no new files there, even for root
        with pytest.raises(AddonError, match=f"the farm bundle cannot be written in {place}"):
            farm_bundle.write_bundle(f"{place}/unik3d_job", s)
    first = farm_bundle.write_bundle(tmp_path / "job", s).read_text()
    again = farm_bundle.write_bundle(tmp_path / "job", s).read_text()   # rewriting our own bundle
    assert first == again
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


@pytest.mark.parametrize("change,needle", [
    ({"chunk_size": 0}, "--chunk-size 0"),
    ({"chunk_size": 151}, "Deadline Cloud's largest chunk"),
    ({"output": "/x/shot.abc"}, "must be a .blend"),
    ({"video": "/none/plate.mkv"}, "video file not found"),
    ({"weights": "/none/w.safetensors"}, "weights not found"),
    ({"weights": "lpiccinelli/unik3d-vits"}, "needs --allow-network"),
    ({"blender": "/opt/blender"}, "either a Blender executable or a Python with bpy"),
    ({"extension_dir": "/tmp"}, "not a UniK3D extension folder"),
])
def test_a_job_that_would_fail_on_the_farm_is_refused_with_nothing_written(tmp_path, change, needle):
    with pytest.raises(AddonError, match=re.escape(needle)):
        farm_bundle.write_bundle(tmp_path / "job", shot(tmp_path, **change))
    assert not (tmp_path / "job").exists() and not list(tmp_path.glob(".job*"))
