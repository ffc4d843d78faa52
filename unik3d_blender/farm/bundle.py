"""A shot as an Open Job Description job bundle (specification `jobtemplate-2023-09`), the folder
AWS Deadline Cloud submits (`deadline bundle submit DIR`) and `openjd run` runs locally:

    DIR/template.yaml          the job: steps Lens (with a locked lens), Infer, Build
    DIR/parameter_values.yaml  the values given when it was written (Deadline's list format)
    DIR/openjd_parameters.yaml the same values as `openjd run -p file://...` reads them
    DIR/asset_references.yaml  the files job attachments carry to and from the nodes
    DIR/extension/             model/ and unik3d_blender/, unless a shared copy was named
    DIR/README.md              how to submit and run it

Non-path parameters default to their written values; OpenJD allows a PATH default only inside
the bundle, so the paths come from the values files (`openjd run DIR/template.yaml -p
file://DIR/openjd_parameters.yaml` runs the bundle as written). The steps:
  - Lens (only with a locked lens): one task estimating the lens every chunk conditions on.
  - Infer: a task per chunk of frames — OpenJD's TASK_CHUNKING extension (`CHUNK[INT]`, chunks
    such as `1-44`, `3-3`, `1-33:2`), or without it a plain INT range-step over the frames'
    positions (`1-FrameCount:ChunkSize`). Each runs `python -m model frames` on the runtime's
    interpreter (torch, no Blender) into the cache folder; resumable, several at once.
  - Build: after every Infer task, `python -m unik3d_blender VIDEO --from-predictions CACHE`
    with the shot options (a Python with the bpy module, or Blender's own executable through
    `farm/launch.py`), writing the .blend and its PC2 cache beside it.
The writer is bpy-free; `write_bundle` checks everything before writing, and writes into a
temporary folder renamed into place, so a failure leaves nothing behind.
"""
from __future__ import annotations

import os
import re
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path

from .. import validate
from ..errors import AddonError
from . import yaml_out
from .frames import format_shot

SPEC = "jobtemplate-2023-09"
MARKER = "UniK3D for Blender farm job"   # first comment line of a template we wrote
MAX_CHUNK = 150                          # Deadline Cloud's limit on a CHUNK[INT] task count
EXTENSION_PARTS = ("__init__.py", "blender_manifest.toml", "LICENSE", "model", "unik3d_blender")
ROOT = Path(__file__).resolve().parents[2]   # the extension root: model/ and unik3d_blender/


@dataclass
class FarmShot:
    """What the job runs. Paths are as the submitting machine sees them (Deadline maps them)."""
    video: str
    frames: list[int]
    output: str                        # the .blend the Build step writes
    cache_dir: str                     # the per-frame predictions (Infer writes, Build reads)
    runtime_python: str                # interpreter with torch on the Infer nodes
    step: int = 1
    chunk_size: int = 10
    weights: str | None = None         # file, snapshot folder, hub id, or None (bundled model)
    allow_network: bool = False
    resolution_level: int = 9
    precision: str = "exact"
    device: str = "cpu"
    lock_lens: bool = False
    lens_samples: int = 5
    blender_python: str | None = None  # a Python with the bpy module for Build ...
    blender: str | None = None         # ... or a Blender executable
    extension_dir: str | None = None   # a shared copy of the extension; None = copy into DIR
    task_chunking: bool = True
    # Build's shot options (checked by the command line before they get here)
    stabilise: str = "off"
    outputs: tuple[str, ...] = ("mesh", "points", "camera")
    max_vertices: int | None = None
    open_blend: str | None = None
    along_camera: str | None = None
    scale_solve: str | None = None
    fuse: int | None = None
    fuse_voxel: float | None = None
    fuse_ply: str | None = None
    fuse_mesh: bool = False
    fuse_mesh_voxel: float | None = None
    command: str = ""                  # the command that wrote the bundle, for its header


def check(shot: FarmShot) -> None:
    """What would make the job fail on the farm, found here instead (one line each)."""
    if not os.path.isfile(shot.video):
        raise AddonError(f"{shot.video}: video file not found")
    if not shot.frames:
        raise AddonError("farm job: no frames")
    if not 1 <= shot.chunk_size <= MAX_CHUNK:
        raise AddonError(f"--chunk-size {shot.chunk_size}: must be 1 to {MAX_CHUNK} frames "
                         "(Deadline Cloud's largest chunk)")
    if not shot.output.lower().endswith(".blend"):
        raise AddonError(f"{shot.output}: the output must be a .blend file")
    if (shot.blender is None) == (shot.blender_python is None):
        raise AddonError("farm job: give either a Blender executable or a Python with bpy for the Build step")
    if not shot.runtime_python:
        raise AddonError("farm job: no interpreter with torch for the Infer step (--python or --runtime-dir)")
    if shot.weights and not os.path.exists(shot.weights):
        if not re.fullmatch(r"[\w.-]+/[\w.-]+", shot.weights):
            raise AddonError(f"{shot.weights}: weights not found")
        if not shot.allow_network:
            raise AddonError(f"--weights {shot.weights}: a hub id needs --allow-network (the nodes "
                             "download it)")
    if shot.extension_dir is not None:
        root = Path(shot.extension_dir)
        if not (root / "model" / "frames_cli.py").is_file() or not (root / "unik3d_blender").is_dir():
            raise AddonError(f"{shot.extension_dir}: not a UniK3D extension folder (no model/ and "
                             "unik3d_blender/ with the farm commands)")
    if shot.open_blend is not None and not os.path.isfile(shot.open_blend):
        raise AddonError(f"--open {shot.open_blend}: .blend file not found")


# -- parameters -------------------------------------------------------------------------------
def _path(name: str, value: str, kind: str, flow: str, label: str, description: str,
          control: str | None = None, group: str = "Files") -> dict:
    ui = {"label": label, "groupLabel": group}
    if control:
        ui["control"] = control
    return {"name": name, "type": "PATH", "objectType": kind, "dataFlow": flow, "minLength": 1,
            "default": value, "userInterface": ui, "description": description}


def _parameters(shot: FarmShot, extension_dir: str) -> list[dict]:
    n = len(shot.frames)
    p = [
        _path("Video", shot.video, "FILE", "IN", "Video", "The movie the shot is made from (frame N "
              "is its N-th frame, 1-based).", "CHOOSE_INPUT_FILE"),
        _path("CacheDir", shot.cache_dir, "DIRECTORY", "INOUT", "Predictions folder",
              "Where the Infer tasks write one frame_NNNNNN.npz per frame and the Build step reads "
              "them. Frames already there are not predicted again.", "CHOOSE_DIRECTORY"),
        _path("OutputBlend", shot.output, "FILE", "OUT", "Output .blend", "The shot's .blend; its "
              "PC2 cache is written beside it, in <video name>_unik3d/.", "CHOOSE_OUTPUT_FILE"),
        {"name": "Frames", "type": "STRING", "minLength": 1, "default": format_shot(shot.frames, shot.step),
         "userInterface": {"label": "Frames", "groupLabel": "Shot"},
         "description": "Video frames of the shot, one run: A-B, or A-B:STEP for every STEP-th frame."},
        {"name": "ChunkSize", "type": "INT", "minValue": 1, "maxValue": MAX_CHUNK, "default": shot.chunk_size,
         "userInterface": {"label": "Frames per Infer task", "groupLabel": "Shot"},
         "description": "How many frames one Infer task predicts (its model load is paid once)."},
        {"name": "ResolutionLevel", "type": "INT", "minValue": 0, "maxValue": 9,
         "default": shot.resolution_level, "userInterface": {"label": "Resolution level", "groupLabel": "Model"},
         "description": "The network's input size, 0 (smallest) to 9."},
        {"name": "Precision", "type": "STRING", "allowedValues": ["exact", "fast"], "default": shot.precision,
         "userInterface": {"control": "DROPDOWN_LIST", "label": "Precision", "groupLabel": "Model"},
         "description": "exact: fp32 everywhere; fast: fp16 on CUDA, bf16 on CPUs that have it."},
        {"name": "Device", "type": "STRING", "minLength": 1, "default": shot.device,
         "userInterface": {"label": "Device", "groupLabel": "Model"},
         "description": "Where the network runs on the Infer nodes: cpu, cuda, cuda:N or mps."},
        {"name": "RuntimePython", "type": "STRING", "minLength": 1, "default": shot.runtime_python,
         "userInterface": {"label": "Runtime interpreter", "groupLabel": "Nodes"},
         "description": "The Python with torch on the Infer nodes: the managed runtime's "
                        "<runtime folder>/env/bin/python (Windows: env\\Scripts\\python.exe), or any "
                        "Python with torch, numpy, Pillow, safetensors and av."},
        # The bundle's own copy travels with the job; a shared installation is only named.
        _path("ExtensionDir", extension_dir, "DIRECTORY", "NONE" if shot.extension_dir else "IN",
              "UniK3D extension folder", "The folder holding model/ and unik3d_blender/ (the bundle's "
              "own copy, or a shared installation); it is put on PYTHONPATH.", "CHOOSE_DIRECTORY", "Nodes"),
    ]
    if shot.blender is not None:
        p.append({"name": "BlenderExecutable", "type": "STRING",
                  "minLength": 1, "default": shot.blender,
                  "userInterface": {"label": "Blender", "groupLabel": "Nodes"},
                  "description": "Blender on the Build node (4.2 to 5.0), run in the background."})
    else:
        p.append({"name": "BlenderPython", "type": "STRING",
                  "minLength": 1, "default": shot.blender_python,
                  "userInterface": {"label": "Python with bpy", "groupLabel": "Nodes"},
                  "description": "A Python on the Build node that imports bpy (pip install bpy)."})
    if shot.weights:
        if os.path.exists(shot.weights):
            p.append(_path("Weights", shot.weights, "DIRECTORY" if os.path.isdir(shot.weights) else "FILE",
                           "IN", "Weights", "The UniK3D checkpoint (.safetensors, .pth or a snapshot "
                           "folder).", "CHOOSE_INPUT_FILE" if os.path.isfile(shot.weights) else
                           "CHOOSE_DIRECTORY", "Model"))
        else:
            p.append({"name": "Weights", "type": "STRING", "minLength": 1, "default": shot.weights,
                      "userInterface": {"label": "Weights (hub id)", "groupLabel": "Model"},
                      "description": "A Hugging Face hub id; the nodes download it (network allowed)."})
    if shot.lock_lens:
        p.append({"name": "LensSamples", "type": "INT", "minValue": 1, "maxValue": 1000,
                  "default": shot.lens_samples, "userInterface": {"label": "Lens samples", "groupLabel": "Model"},
                  "description": "Frames of the shot the locked lens is estimated from."})
    if not shot.task_chunking:
        p.append({"name": "FrameCount", "type": "INT", "minValue": 1, "default": n,
                  "userInterface": {"label": "Frame count", "groupLabel": "Shot"},
                  "description": "How many frames Frames holds: the Infer tasks' starts are cut from "
                                 "it. Change it with Frames."})
    p.append({"name": "Stabilise", "type": "STRING", "allowedValues": ["off", "scale", "scale+lens"],
              "default": shot.stabilise,
              "userInterface": {"control": "DROPDOWN_LIST", "label": "Stabilise", "groupLabel": "Shot"},
              "description": "scale: align each frame's scale to its neighbours; scale+lens: also "
                             "smooth the per-frame lens."})
    if shot.open_blend is not None:
        p.append(_path("TrackedBlend", shot.open_blend, "FILE", "IN", "Tracked .blend",
                       "The .blend the shot is built in (its tracked camera, its movie clip).",
                       "CHOOSE_INPUT_FILE", "Shot"))
    if shot.along_camera is not None:
        p.append({"name": "AlongCamera", "type": "STRING", "minLength": 1, "default": shot.along_camera,
                  "userInterface": {"label": "Along camera", "groupLabel": "Shot"},
                  "description": "The animated camera in the tracked .blend the shot follows."})
    if shot.scale_solve is not None:
        p.append({"name": "ScaleSolveClip", "type": "STRING", "minLength": 1, "default": shot.scale_solve,
                  "userInterface": {"label": "Scale solve of clip", "groupLabel": "Shot"},
                  "description": "The movie clip whose camera solve is scaled to metres."})
    if shot.fuse is not None:
        p.append({"name": "FuseEvery", "type": "INT", "minValue": 1, "default": shot.fuse,
                  "userInterface": {"label": "Fuse every Nth frame", "groupLabel": "Fuse"},
                  "description": "Fuse every N-th frame into one world-space cloud."})
        if shot.fuse_voxel is not None:
            p.append({"name": "FuseVoxel", "type": "FLOAT", "minValue": 0.0001, "default": float(shot.fuse_voxel),
                      "userInterface": {"label": "Fuse voxel (m)", "groupLabel": "Fuse"},
                      "description": "The fused cloud's voxel in metres."})
        if shot.fuse_mesh_voxel is not None:
            p.append({"name": "FuseMeshVoxel", "type": "FLOAT", "minValue": 0.0001,
                      "default": float(shot.fuse_mesh_voxel),
                      "userInterface": {"label": "Fused mesh voxel (m)", "groupLabel": "Fuse"},
                      "description": "The fused mesh's voxel in metres."})
        if shot.fuse_ply is not None:
            p.append(_path("FusePly", shot.fuse_ply, "FILE", "OUT", "Fused cloud PLY",
                           "Also write the fused cloud here.", "CHOOSE_OUTPUT_FILE", "Fuse"))
    return p


def _names(params: list[dict]) -> set[str]:
    return {p["name"] for p in params}


# -- steps ------------------------------------------------------------------------------------
def _model_args(shot: FarmShot, names: set[str]) -> list[str]:
    args = ["--out", "{{Param.CacheDir}}", "--resolution-level", "{{Param.ResolutionLevel}}",
            "--device", "{{Param.Device}}", "--precision", "{{Param.Precision}}"]
    if "Weights" in names:
        args += ["--weights", "{{Param.Weights}}"]
    if shot.allow_network:
        args.append("--allow-network")
    if shot.lock_lens:
        args += ["--lock-lens", "--lens-frames", "{{Param.Frames}}", "--lens-samples", "{{Param.LensSamples}}"]
    return args


def _gpu(shot: FarmShot) -> dict:
    if not shot.device.startswith("cuda"):
        return {}
    return {"hostRequirements": {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}}


def _lens_step(shot: FarmShot, names: set[str]) -> dict:
    return {"name": "Lens",
            "description": "Estimate the locked lens once, from frames sampled across the shot; "
                           "every Infer task conditions on it (CacheDir/lens.npz).",
            **_gpu(shot),
            "script": {"actions": {"onRun": {
                "command": "{{Param.RuntimePython}}",
                "args": ["-m", "model", "frames", "{{Param.Video}}", "--frames", "{{Param.Frames}}",
                         "--lens-only", *_model_args(shot, names)]}}}}


def _infer_step(shot: FarmShot, names: set[str]) -> dict:
    if shot.task_chunking:
        space = {"name": "Chunk", "type": "CHUNK[INT]", "range": "{{Param.Frames}}",
                 "chunks": {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "NONCONTIGUOUS"}}
        frames = ["--frames", "{{Task.Param.Chunk}}"]
    else:
        space = {"name": "ChunkStart", "type": "INT", "range": "1-{{Param.FrameCount}}:{{Param.ChunkSize}}"}
        frames = ["--frames", "{{Param.Frames}}", "--chunk-start", "{{Task.Param.ChunkStart}}",
                  "--chunk-size", "{{Param.ChunkSize}}", "--frame-count", "{{Param.FrameCount}}"]
    step = {"name": "Infer",
            "description": "UniK3D on a chunk of the shot's frames, no Blender needed: one "
                           "frame_NNNNNN.npz per frame into CacheDir. A task run again skips the "
                           "frames already there.",
            **_gpu(shot),
            "parameterSpace": {"taskParameterDefinitions": [space]},
            "script": {"actions": {"onRun": {
                "command": "{{Param.RuntimePython}}",
                "args": ["-m", "model", "frames", "{{Param.Video}}", *frames, *_model_args(shot, names)]}}}}
    if shot.lock_lens:
        step["dependencies"] = [{"dependsOn": "Lens"}]
    return step


def _shot_args(shot: FarmShot, names: set[str]) -> list[str]:
    args = ["{{Param.Video}}", "--from-predictions", "{{Param.CacheDir}}", "--frames", "{{Param.Frames}}",
            "--stabilise", "{{Param.Stabilise}}"]
    if tuple(shot.outputs) != ("mesh", "points", "camera"):
        args += ["--outputs", ",".join(shot.outputs)]
    if shot.max_vertices is not None:
        args += ["--max-vertices", str(int(shot.max_vertices))]
    for name, option in (("TrackedBlend", "--open"), ("AlongCamera", "--along-camera"),
                         ("ScaleSolveClip", "--scale-solve"), ("FuseEvery", "--fuse"),
                         ("FuseVoxel", "--fuse-voxel"), ("FusePly", "--fuse-ply"),
                         ("FuseMeshVoxel", "--fuse-mesh-voxel")):
        if name in names:
            args += [option, "{{Param.%s}}" % name]
    if shot.fuse is not None and shot.fuse_mesh:
        args.append("--fuse-mesh")
    return args + ["-o", "{{Param.OutputBlend}}"]


def _build_step(shot: FarmShot, names: set[str]) -> dict:
    if shot.blender is not None:
        run = {"command": "{{Param.BlenderExecutable}}",
               "args": ["-b", "--factory-startup", "--python-exit-code", "1", "--python",
                        "{{Param.ExtensionDir}}/unik3d_blender/farm/launch.py", "--", "unik3d_blender",
                        *_shot_args(shot, names)]}
    else:
        run = {"command": "{{Param.BlenderPython}}", "args": ["-m", "unik3d_blender", *_shot_args(shot, names)]}
    return {"name": "Build",
            "description": "The shot from the predictions, exactly as a single machine builds it: "
                           "the .blend, its PC2 cache beside it, the shot options applied. It "
                           "refuses a cache with frames missing, naming them.",
            "dependencies": [{"dependsOn": "Infer"}],
            "script": {"actions": {"onRun": run}}}


def _inside(path: str, folder: Path) -> str | None:
    """`path` relative to the bundle folder when it lies inside it: OpenJD joins a PATH default
    to the template's folder and refuses one that walks out of it."""
    try:
        rel = os.path.relpath(path, folder)
    except ValueError:   # another drive
        return None
    return None if rel == os.pardir or rel.startswith(os.pardir + os.sep) else rel


def template(shot: FarmShot, extension_dir: str, folder: Path) -> dict:
    """The job template (a dict in the 2023-09 schema) of a bundle in `folder`. A PATH default is
    kept only for a path inside the bundle (its own extension copy); the values of the others are
    in parameter_values.yaml (Deadline) and openjd_parameters.yaml (`openjd run -p file://...`)."""
    params = _parameters(shot, extension_dir)
    names = _names(params)
    for p in params:
        if p["type"] == "PATH":
            rel = _inside(p["default"], folder)
            if rel is None:
                del p["default"]
            else:
                p["default"] = rel
    steps = ([_lens_step(shot, names)] if shot.lock_lens else []) + [_infer_step(shot, names),
                                                                     _build_step(shot, names)]
    doc = {"specificationVersion": SPEC}
    if shot.task_chunking:
        doc["extensions"] = ["TASK_CHUNKING"]
    doc.update({
        "name": f"UniK3D shot {Path(shot.video).name} {format_shot(shot.frames, shot.step)}"[:128],
        "description": "Video → animated metric 3D shot (UniK3D): Infer on nodes with the runtime, "
                       "then Build the .blend.",
        "parameterDefinitions": params,
        "jobEnvironments": [{
            "name": "UniK3DExtension",
            "description": "Puts the UniK3D extension on PYTHONPATH for python -m model / unik3d_blender.",
            "variables": {"PYTHONPATH": "{{Param.ExtensionDir}}", "PYTHONUNBUFFERED": "1"}}],
        "steps": steps})
    return doc


def parameter_values(shot: FarmShot, extension_dir: str) -> dict:
    """Deadline Cloud's parameter_values.yaml: every job parameter's value, paths absolute."""
    return {"parameterValues": [{"name": p["name"], "value": p["default"]}
                                for p in _parameters(shot, extension_dir)]}


def openjd_parameters(shot: FarmShot, extension_dir: str) -> dict:
    """The same values as the mapping `openjd run -p file://openjd_parameters.yaml` reads."""
    return {p["name"]: p["default"] for p in _parameters(shot, extension_dir)}


def asset_references(shot: FarmShot, extension_dir: str) -> dict:
    """Job attachments: inputs carried to the nodes, outputs carried back."""
    files = [shot.video] + [p for p in (shot.open_blend,) if p]
    dirs = [] if shot.extension_dir else [extension_dir]
    if shot.weights and os.path.isfile(shot.weights):
        files.append(shot.weights)
    elif shot.weights and os.path.isdir(shot.weights):
        dirs.append(shot.weights)
    if os.path.isdir(shot.cache_dir):   # a resubmitted job reuses the frames it has
        dirs.append(shot.cache_dir)
    outs = [shot.cache_dir, str(Path(shot.output).parent)]
    if shot.fuse_ply:
        outs.append(str(Path(shot.fuse_ply).parent))
    return {"assetReferences": {"inputs": {"filenames": files, "directories": dirs},
                                "outputs": {"directories": sorted(set(outs))}, "referencedPaths": []}}


def _readme(shot: FarmShot, folder: Path) -> str:
    tpl = shlex.quote(str(folder / "template.yaml"))
    values = shlex.quote("file://" + str(folder / "openjd_parameters.yaml"))
    chunk = "-tp Chunk=1-10" if shot.task_chunking else "-tp ChunkStart=1"
    return f"""# UniK3D farm job: {Path(shot.video).name}, frames {format_shot(shot.frames, shot.step)}

Written by:

    {shot.command or '(the strip panel: Write Farm Job)'}

Submit to AWS Deadline Cloud (job attachments carry the video, the weights and the extension
folder; the runtime interpreter and Blender must already be on the nodes):

    deadline bundle submit {shlex.quote(str(folder))}

Run it on this machine with Open Job Description's CLI (pip install openjd-cli):

    openjd run {tpl} -p {values} --step Build --run-dependencies

One Infer chunk by hand, e.g. on a second machine that shares the predictions folder:

    openjd run {tpl} -p {values} --step Infer {chunk}
"""


def _copy_extension(dest: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    dest.mkdir()
    for part in EXTENSION_PARTS:
        src = ROOT / part
        if src.is_dir():
            shutil.copytree(src, dest / part, ignore=ignore)
        elif src.is_file():
            shutil.copy2(src, dest / part)


def _is_ours(folder: Path) -> bool:
    try:
        with open(folder / "template.yaml", encoding="utf-8") as fh:
            return MARKER in fh.readline()
    except OSError:
        return False


def check_folder(folder: str | os.PathLike) -> Path:
    """The bundle folder: new, empty, or a bundle this writer made (rewritten)."""
    folder = Path(folder).expanduser().absolute()
    if folder.exists():
        if not folder.is_dir():
            raise AddonError(f"{folder}: --farm-bundle is a file, expected a folder")
        if any(folder.iterdir()) and not _is_ours(folder):
            raise AddonError(f"{folder}: folder is not empty and is not a UniK3D farm bundle; "
                             "choose a new folder")
    elif not folder.parent.is_dir():
        raise AddonError(f"{folder}: folder {folder.parent} does not exist")
    # The bundle is made beside it under a temporary name and renamed: its parent must take files
    # (a real write: permissions say nothing for root, /proc or a read-only mount).
    validate.probe_folder(str(folder.parent), f"{folder}: the farm bundle")
    return folder


def write_bundle(folder: str | os.PathLike, shot: FarmShot) -> Path:
    """Write the bundle (see the module docstring); returns its template path."""
    check(shot)
    folder = check_folder(folder)
    tmp = folder.with_name(f".{folder.name}.part{os.getpid()}")
    old = folder.with_name(f".{folder.name}.old{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        if shot.extension_dir is None:
            _copy_extension(tmp / "extension")
            extension_dir = str(folder / "extension")
        else:
            extension_dir = str(Path(shot.extension_dir).absolute())
        doc = template(shot, extension_dir, folder)
        header = f"{MARKER} ({SPEC}): {Path(shot.video).name}\nWritten by: {shot.command or 'Write Farm Job'}"
        (tmp / "template.yaml").write_text(yaml_out.dumps(doc, header), encoding="utf-8")
        (tmp / "parameter_values.yaml").write_text(
            yaml_out.dumps(parameter_values(shot, extension_dir)), encoding="utf-8")
        (tmp / "openjd_parameters.yaml").write_text(
            yaml_out.dumps(openjd_parameters(shot, extension_dir)), encoding="utf-8")
        (tmp / "asset_references.yaml").write_text(
            yaml_out.dumps(asset_references(shot, extension_dir)), encoding="utf-8")
        (tmp / "README.md").write_text(_readme(shot, folder), encoding="utf-8")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not folder.exists():
            os.replace(old, folder)
        raise AddonError(f"{folder}: cannot write the farm bundle ({exc.strerror or exc})") from None
    shutil.rmtree(old, ignore_errors=True)
    return folder / "template.yaml"

