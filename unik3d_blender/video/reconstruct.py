"""Reconstructing a strip or a video file into a shot (blocking): the checks, the ShotJob, and the
runner that feeds it frames. The job itself is `shot.py`."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import bpy

from ..errors import AddonError
from . import along as _along
from . import shot as _shot
from . import strip as _strip
from .grid import DEFAULT_MAX_VERTICES
from .shot_stabilise import check_mode as check_stabilise

__all__ = ["reconstruct_strip", "reconstruct_video", "default_cache_dir", "make_strip_job"]


def _safe(name: str) -> str:
    keep = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
    return keep.strip("._") or "shot"


def default_cache_dir(name: str) -> Path:
    """`<blend folder>/<blend name>_unik3d/<name>`; AddonError for an unsaved file."""
    blend = bpy.data.filepath
    if not blend:
        raise AddonError("save the .blend first (the frame cache goes next to it) or choose a "
                         "cache folder")
    base = Path(blend)
    return base.parent / f"{base.stem}_unik3d" / _safe(name)


def _blend_dir() -> str | None:
    return os.path.dirname(bpy.data.filepath) if bpy.data.filepath else None


def make_strip_job(strip=None, scene=None, *, frame_start: int | None = None,
                   frame_end: int | None = None, step: int = 1, resolution_level: int = 9,
                   outputs: tuple[str, ...] = ("mesh", "points", "camera"), lock_lens: bool = False,
                   lens_samples: int = 5, cache_dir: str | os.PathLike | None = None,
                   max_vertices: int = DEFAULT_MAX_VERTICES, keep_npz: bool = False,
                   model_key: str = "default", along_camera: str | None = None,
                   stabilise: str = "off") -> _shot.ShotJob:
    """The ShotJob for a strip (default: the scene's active strip), checked; nothing built yet.
    `along_camera`: name of an animated camera the shot follows into world space (along.py)."""
    scene = scene or bpy.context.scene
    camera = _along.check_camera(scene, along_camera)
    check_stabilise(stabilise)
    if strip is None:
        source = _strip.active_source(scene)
    else:
        source = _strip.from_strip(strip, scene)
    timeline, frames = source.frames(frame_start, frame_end, step)
    cache = Path(bpy.path.abspath(str(cache_dir))) if cache_dir else default_cache_dir(source.name)
    return _shot.ShotJob(source, timeline, frames, cache, name=source.name, step=step,
                         resolution_level=resolution_level, lock_lens=lock_lens,
                         lens_samples=lens_samples, max_vertices=max_vertices, outputs=outputs,
                         keep_npz=keep_npz, model_key=model_key, scene=scene,
                         blend_dir=_blend_dir(), along_camera=camera, stabilise=stabilise)


def _default_runner(python, weights, device, allow_network, precision="exact") -> _shot.Runner:
    return _shot.worker_runner(python, weights, device, allow_network, precision)


def reconstruct_strip(strip=None, scene=None, *, runner: _shot.Runner | None = None,
                      python: str | None = None, weights: str | None = None, device: str = "cpu",
                      allow_network: bool = False,
                      on_progress: Callable[[_shot.ShotJob], None] | None = None,
                      job_out: dict | None = None, **options) -> dict:
    """Reconstruct a movie / image strip frame by frame (blocking). Returns the job summary:
    {"done", "total", "cache", "meta", "objects", ["lens"]}. Options: see `make_strip_job`.
    `job_out["job"]` receives the ShotJob (to inspect it after an interruption)."""
    options.setdefault("model_key", model_key(weights))
    job = make_strip_job(strip, scene, **options)
    if job_out is not None:
        job_out["job"] = job
    runner = runner or _default_runner(python, weights, device, allow_network)
    return _shot.run(job, runner, on_progress)


def reconstruct_video(path: str | os.PathLike, frames: list[int] | None = None, *,
                      step: int = 1, cache_dir: str | os.PathLike | None = None,
                      n_frames: int | None = None, lens_frames: list[int] | None = None,
                      runner: _shot.Runner | None = None, python: str | None = None,
                      weights: str | None = None, device: str = "cpu", allow_network: bool = False,
                      precision: str = "exact", scene=None, blend_dir: str | None = None,
                      along_camera: str | None = None,
                      on_progress: Callable[[_shot.ShotJob], None] | None = None,
                      job_out: dict | None = None, **options) -> dict:
    """Headless: reconstruct video frames (1-based, keyed on the same timeline frames).

    `frames` defaults to the whole clip; `n_frames` (the clip length) comes from Blender's movie
    reader when not given — the worker checks the range again with PyAV.
    """
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise AddonError(f"{path}: video file not found")
    camera = _along.check_camera(scene or bpy.context.scene, along_camera)
    check_stabilise(options.get("stabilise", "off"))
    if n_frames is None:
        n_frames = _movie_frames(path)
    # No frame rate here: the worker's reply carries the one PyAV reads.
    source = _strip.from_video_file(path, n_frames or 10**9)
    if frames is None:
        if not n_frames:
            raise AddonError(f"{path}: cannot tell the clip's length; give the frames (--frames A-B)")
        frames = list(range(1, n_frames + 1, step))
    frames = sorted(set(int(f) for f in frames))
    if n_frames and frames[-1] > n_frames:
        raise AddonError(f"{path}: frames {frames[0]}-{frames[-1]} are outside the clip "
                         f"(it has {n_frames} frames, 1-{n_frames})")
    if frames[0] < 1:
        raise AddonError(f"{path}: frame numbers start at 1")
    cache = Path(cache_dir) if cache_dir else Path(path).with_name(f"{Path(path).stem}_unik3d")
    options.setdefault("model_key", model_key(weights))
    job = _shot.ShotJob(source, list(frames), list(frames), cache, name=Path(path).stem, step=step,
                        lens_frames=lens_frames, scene=scene or bpy.context.scene,
                        blend_dir=blend_dir, along_camera=camera, **options)
    if job_out is not None:
        job_out["job"] = job
    runner = runner or _default_runner(python, weights, device, allow_network, precision)
    return _shot.run(job, runner, on_progress)


def model_key(weights: str | None) -> str:
    """Names the network for the cache: an absolute path, a hub id, or the default."""
    if not weights:
        return "default"
    return os.path.abspath(weights) if os.path.exists(weights) else str(weights)


def _movie_frames(path: str) -> int:
    """The frame count as Blender's own movie reader sees the file; 0 when it can't read it."""
    image = None
    try:
        image = bpy.data.images.load(path, check_existing=False)
        return int(image.frame_duration) if image.source == "MOVIE" else 0
    except RuntimeError:
        return 0
    finally:
        if image is not None:
            bpy.data.images.remove(image)
