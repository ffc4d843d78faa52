"""A shot's compositing passes: one EXR per frame, `<name>.####.exr` numbered as the plate (the
movie's frame number, an image sequence's own file numbers), from each frame's full-resolution
prediction, which the run keeps while passes are asked for.

Each frame is placed as the shot places it: the rig's evaluated pose at the frame's timeline
frame (a static rig, or one following a tracked camera), the frame's stabilise factor, and the
camera's lens as keyed at that frame (its `worldToNDC`).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .. import validate
from ..errors import AddonError
from ..files import write_replacing
from ..lens.rays import camera_props
from . import passes
from .lens import export_pinhole

PAD = 4


def check_folder(folder: str | os.PathLike) -> str:
    return validate.check_output_folder(folder, "passes")


def plate_number(source, video_frame: int) -> int:
    """The number the plate gives frame `video_frame` (1-based): an image sequence's file number
    when its files are numbered, else the frame itself."""
    if getattr(source, "kind", "") == "SEQUENCE" and isinstance(source.video, list):
        name = os.path.splitext(os.path.basename(source.video[int(video_frame) - 1]))[0]
        digits = re.findall(r"(\d+)", name)
        if digits:
            return int(digits[-1])
    return int(video_frame)


def stem(name: str) -> str:
    base = os.path.splitext(os.path.basename(str(name)))[0]
    return re.sub(r"[^A-Za-z0-9_.-]", "_", base).strip("._") or "shot"


def file_name(name: str, number: int) -> str:
    return f"{stem(name)}.{number:0{PAD}d}.exr"


def _npz(job, video_frame: int) -> Path:
    return Path(job.npz_dir) / f"frame_{int(video_frame):06d}.npz"


def missing_predictions(job, records: list[dict]) -> list[int]:
    """Video frames in `records` whose full-resolution prediction is no longer on disk."""
    return [int(r["v"]) for r in records if not _npz(job, r["v"]).exists()]


def check_resume(job, old: dict | None) -> None:
    """Refuse, before the run, passes for frames an earlier run (its cache JSON `old`, with its
    records) cached without keeping their predictions (the cache holds a coarse grid only)."""
    if not old or old.get("settings") != job.settings():
        return
    gone = missing_predictions(job, old.get("records", []))
    if gone:
        raise AddonError(f"passes: frames {gone[0]}-{gone[-1]} were cached by an earlier run that did not "
                         f"keep their predictions; remove {job.meta_path.name} (and its .pc2) from "
                         f"{job.cache_dir} to reconstruct them again, or write passes for new frames only")


def _pose(obj, depsgraph) -> np.ndarray:
    m = np.array(obj.evaluated_get(depsgraph).matrix_world, np.float64)
    m[:3, :3] /= np.linalg.norm(m[:3, :3], axis=0)   # rigid: the predictions are metric
    return m


def write_shot_passes(job, folder: str | os.PathLike, *, up_axis: str = "Z", half: bool = False,
                      scene=None) -> list[str]:
    """One passes EXR per finished frame of `job` (a finished ShotJob) into `folder`; returns
    the paths. Each file goes to a scratch name first."""
    import bpy
    folder = check_folder(folder)
    records = job.meta.get("records", [])
    if not records:
        raise AddonError("passes: the shot has no finished frames")
    gone = missing_predictions(job, records)
    if gone:
        raise AddonError(f"passes: the predictions of frames {gone[0]}-{gone[-1]} are gone (the cache "
                         "keeps a coarse grid only); run the shot again with passes from the start")
    objects = job.objects or {}
    rig_obj, cam = objects.get("rig"), objects.get("camera")
    if rig_obj is None:
        raise AddonError("passes: the shot has no rig in this file")
    scene = scene or job.scene or bpy.context.scene
    scales = (job.meta.get("stabilise") or {}).get("scales")
    up = passes.up_matrix(up_axis)
    notes = {"shot": str(job.name)}
    if (job.meta.get("stabilise") or {}).get("mode") == "scale+lens":
        notes["lens"] = ("stabilised lens: the camera is the smoothed pinhole; the passes keep each "
                         "frame's predicted rays")
    current = scene.frame_current
    written: list[str] = []
    try:
        for i, rec in enumerate(records):
            with np.load(_npz(job, rec["v"])) as data:
                points = np.asarray(data["points"], np.float32)
                conf = data["confidence"] if "confidence" in data.files else None
                image = data["image"] if "image" in data.files else None
            h, w = points.shape[:2]
            scene.frame_set(int(rec["t"]))
            depsgraph = bpy.context.evaluated_depsgraph_get()
            holder = cam if cam is not None else rig_obj
            pinhole = None
            if cam is not None:
                pinhole = export_pinhole(camera_props(cam.evaluated_get(depsgraph).data), w, h)
            scale = float(scales[i]) if scales and i < len(scales) else 1.0
            frame = passes.Frame(up @ _pose(holder, depsgraph), w, h, pinhole, scale)
            path = os.path.join(folder, file_name(job.name, plate_number(job.source, rec["v"])))
            rows = passes.array_rows(points, conf, image)
            notes_here = dict(notes, frame=str(rec["t"]))
            written.append(write_replacing(   # write(tmp) runs before the loop moves on
                path, lambda tmp, r=rows, f=frame, n=notes_here: passes.write(tmp, r, f, up_axis, half, n),
                "the passes", ".exr"))
    except OSError as exc:
        raise AddonError(f"{folder}: cannot write the passes ({exc.strerror or exc})") from None
    finally:
        scene.frame_set(current)
    return written


def drop_predictions(job) -> None:
    """Delete the kept per-frame predictions (the run kept them for the passes only)."""
    for rec in job.meta.get("records", []):
        try:
            _npz(job, rec["v"]).unlink()
        except OSError:
            pass
