"""Reconstructing a strip or a video file into a shot (blocking): the checks, the ShotJob, and the
runner that feeds it frames. The job itself is `shot.py`."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import bpy

from ..errors import AddonError
from . import along as _along
from . import shot as _shot
from . import strip as _strip
from .options import ShotOptions

__all__ = ["ShotOptions", "reconstruct_strip", "reconstruct_video", "default_cache_dir", "make_strip_job",
           "movie_frames", "movie_fps"]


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


def _job(source, timeline: list[int], frames: list[int], cache: Path, name: str, opts: ShotOptions,
         scene, blend_dir: str | None) -> _shot.ShotJob:
    camera = _along.check_camera(scene, opts.along_camera)
    return _shot.ShotJob(source, timeline, frames, cache, name=name, step=opts.step,
                         resolution_level=opts.resolution_level, lock_lens=opts.lock_lens,
                         lens_frames=list(opts.lens_frames) if opts.lens_frames else None,
                         lens_samples=opts.lens_samples, max_vertices=opts.max_vertices,
                         outputs=opts.outputs, keep_npz=opts.keep_npz or bool(opts.passes),
                         model_key=opts.model_key,
                         scene=scene, blend_dir=blend_dir, along_camera=camera, stabilise=opts.stabilise)


def make_strip_job(strip=None, scene=None, *, frame_start: int | None = None, frame_end: int | None = None,
                   options: ShotOptions | None = None, **option_fields: Any) -> _shot.ShotJob:
    """The ShotJob for a strip (default: the scene's active strip), checked; nothing built yet.
    The options are a `ShotOptions` or its fields as keywords."""
    opts = ShotOptions.make(options, **option_fields)
    scene = scene or bpy.context.scene
    _along.check_camera(scene, opts.along_camera)
    source = _strip.active_source(scene) if strip is None else _strip.from_strip(strip, scene)
    timeline, frames = source.frames(frame_start, frame_end, opts.step)
    cache = Path(bpy.path.abspath(str(opts.cache_dir))) if opts.cache_dir else default_cache_dir(source.name)
    return _job(source, timeline, frames, cache, source.name, opts, scene, _blend_dir())


def worker_runner(options: ShotOptions) -> _shot.Runner:
    """The runner that uses the add-on's worker for these options (their interpreter, or the
    managed runtime's)."""
    from ..worker import client
    python = options.python or client.default_python(options.runtime_dir)
    return _shot.worker_runner(python, options.load_settings)


def reconstruct_strip(strip=None, scene=None, *, frame_start: int | None = None, frame_end: int | None = None,
                      runner: _shot.Runner | None = None,
                      on_progress: Callable[[_shot.ShotJob], None] | None = None,
                      job_out: dict | None = None, options: ShotOptions | None = None,
                      **option_fields: Any) -> dict:
    """Reconstruct a movie / image strip frame by frame (blocking). Returns the job summary:
    {"done", "total", "cache", "meta", "objects", ["lens"]}. The options are a `ShotOptions` or
    its fields as keywords (weights, resolution_level, precision, step, lock_lens, cache_dir,
    along_camera, stabilise, passes: a folder for one compositing passes EXR per frame, ...).
    `job_out["job"]` receives the ShotJob (to inspect it after an interruption)."""
    opts = ShotOptions.make(options, **option_fields)
    job = make_strip_job(strip, scene, frame_start=frame_start, frame_end=frame_end, options=opts)
    if job_out is not None:
        job_out["job"] = job
    return _run(job, runner or worker_runner(opts), on_progress, opts)


def reconstruct_video(path: str | os.PathLike, frames: list[int] | None = None, *,
                      n_frames: int | None = None, runner: _shot.Runner | None = None, scene=None,
                      blend_dir: str | None = None,
                      on_progress: Callable[[_shot.ShotJob], None] | None = None,
                      job_out: dict | None = None, options: ShotOptions | None = None,
                      **option_fields: Any) -> dict:
    """Headless: reconstruct video frames (1-based, keyed on the same timeline frames).

    `frames` defaults to the whole clip (every `step`-th); `n_frames` (the clip length) comes
    from Blender's movie reader when not given — the worker checks the range again with PyAV.
    The options are a `ShotOptions` or its fields as keywords; the cache defaults to
    `<video folder>/<video name>_unik3d`.
    """
    opts = ShotOptions.make(options, **option_fields)
    path = os.path.abspath(os.fspath(path))
    if not os.path.isfile(path):
        raise AddonError(f"{path}: video file not found")
    scene = scene or bpy.context.scene
    _along.check_camera(scene, opts.along_camera)
    if n_frames is None:
        n_frames = movie_frames(path)
    # No frame rate here: the worker's reply carries the one PyAV reads.
    source = _strip.from_video_file(path, n_frames or 10**9)
    if frames is None:
        if not n_frames:
            raise AddonError(f"{path}: Blender cannot read this movie's length (is it a movie it can "
                             "decode?); give the frames (--frames A-B) to let the worker read it")
        frames = list(range(1, n_frames + 1, opts.step))
    frames = sorted(set(int(f) for f in frames))
    if n_frames and frames[-1] > n_frames:
        raise AddonError(f"{path}: frames {frames[0]}-{frames[-1]} are outside the clip "
                         f"(it has {n_frames} frames, 1-{n_frames})")
    if frames[0] < 1:
        raise AddonError(f"{path}: frame numbers start at 1")
    cache = Path(opts.cache_dir) if opts.cache_dir else Path(path).with_name(f"{Path(path).stem}_unik3d")
    job = _job(source, list(frames), list(frames), cache, Path(path).stem, opts, scene, blend_dir)
    if job_out is not None:
        job_out["job"] = job
    return _run(job, runner or worker_runner(opts), on_progress, opts)


def _run(job: _shot.ShotJob, runner: _shot.Runner, on_progress, opts: ShotOptions) -> dict:
    """The run, then (once every frame is in) the passes, one EXR per frame; the per-frame
    predictions kept for them are dropped unless `keep_npz` asked to keep them."""
    if not opts.passes:
        return _shot.run(job, runner, on_progress)
    from ..handoff import shot_passes
    shot_passes.check_resume(job, _shot.load_meta(job.meta_path))
    summary = _shot.run(job, runner, on_progress)
    summary["passes"] = shot_passes.write_shot_passes(job, opts.passes, up_axis=opts.up_axis,
                                                      half=opts.passes_half)
    if not opts.keep_npz:
        shot_passes.drop_predictions(job)
    return summary


def movie_frames(path: str) -> int:
    """The frame count as Blender's own movie reader sees the file; 0 when it can't read it."""
    image = None
    try:
        image = bpy.data.images.load(path, check_existing=False)
        # A file Blender cannot decode still loads, as one frame of no pixels: unknown length
        # then (the worker reads the file itself and says what is wrong with it).
        if image.source != "MOVIE" or not image.size[0]:
            return 0
        return int(image.frame_duration)
    except RuntimeError:
        return 0
    finally:
        if image is not None:
            bpy.data.images.remove(image)


def movie_fps(path: str) -> float:
    """The frame rate as Blender's movie clip reader sees the file; 0.0 when it can't read it."""
    clip = None
    try:
        clip = bpy.data.movieclips.load(path, check_existing=False)
        return float(clip.fps or 0.0)
    except RuntimeError:
        return 0.0
    finally:
        if clip is not None:
            bpy.data.movieclips.remove(clip)
