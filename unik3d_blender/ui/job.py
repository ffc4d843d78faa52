"""From the operator's choices to a `ReconstructJob`, checked before anything changes.

The job itself (worker, load, predict, build) lives in `job.py`; here are only the UI's
concerns: which image and camera the user meant, the preferences, a status line, and the last
prediction kept so that "Adjust Last Operation" rebuilds without running the network again.
"""
from __future__ import annotations

import itertools
import os
import shutil
import tempfile
from typing import Any

import bpy

from .. import choices
from ..errors import AddonError
from ..pipeline.photos import IMAGE_EXTENSIONS  # noqa: F401  (the file browser's and the drop's filter)

# Worker stages → (start, end) of the overall progress bar.
_STAGE_SPAN = {"worker": (0.0, 0.05), "load": (0.05, 0.15), "predict": (0.15, 0.9), "build": (0.9, 1.0)}


def job_kwargs(context, props: Any, *, resolution_level: int = -1,
               settings: dict | None = None, filepath: str | None = None) -> dict[str, Any]:
    """Keyword arguments for `ReconstructJob` / `reconstruct_image` from the reconstruct choices
    on `props` (the operator, or the sidebar's settings: `operators.RECONSTRUCT_PROPS`) and the
    preferences (`settings`, default: this add-on's); AddonError on the first problem.
    `filepath`: the photo file, instead of `props.filepath` (the first of several).

    Only looks things up: no Blender data is created or changed here."""
    from .settings import get_settings, resolve_python, resolve_weights
    settings = settings if settings is not None else get_settings(context)
    source, image, camera, camera_json = props.source, props.image, props.camera, props.camera_json
    filepath = props.filepath if filepath is None else filepath
    outputs = tuple(c.value for c in choices.OUTPUTS if getattr(props, f"use_{c.value}"))
    if not outputs:
        raise AddonError("Choose at least one output: mesh, points, camera or ray fan")
    if source == 'IMAGE':
        img = bpy.data.images.get(image) if image else None
        if img is None:
            raise AddonError(f"Image '{image}' not found in this file" if image else "No image chosen")
        if img.source in {'MOVIE', 'SEQUENCE'}:
            raise AddonError(f"Image '{img.name}' is a {img.source.lower()}: use Reconstruct Strip "
                             "in the Video Sequencer for videos")
        target: Any = img
    else:
        if not filepath:
            raise AddonError("No image file chosen")
        target = absolute(filepath)
    cam: Any = None
    if camera == 'SCENE':
        cam = context.scene.camera
        if cam is None or cam.type != 'CAMERA':
            raise AddonError("The scene has no camera to condition on: add one, or let UniK3D predict it")
    elif camera == 'JSON':
        if not camera_json:
            raise AddonError("No camera file chosen: pick a camera .json")
        cam = absolute(camera_json)
    weights, allow_network = resolve_weights(settings)
    level = settings["resolution_level"] if resolution_level < 0 else resolution_level
    align = settings.get("align", "AUTO") if props.align == 'DEFAULT' else props.align
    return {"image": target, "weights": weights, "camera": cam, "resolution_level": int(level),
            "outputs": outputs, "python": resolve_python(settings), "device": settings["device"],
            "precision": settings["precision"], "allow_network": allow_network,
            "mesh_step": int(props.mesh_step) or None, "exact_rig": props.exact_rig,
            "align": choices.from_identifier(align, choices.ALIGN)}


def absolute(path: str) -> str:
    """A path as the user typed or picked it (maybe relative to the .blend: //...), made absolute."""
    return os.path.abspath(bpy.path.abspath(path))


def status(job) -> tuple[str, float]:
    """(one status line, overall fraction 0–1) for a running `ReconstructJob` or `BatchJob`
    (which says which photo of how many)."""
    stage = getattr(job, "stage", "") or "worker"
    fraction = min(max(float(getattr(job, "fraction", 0.0) or 0.0), 0.0), 1.0)
    lo, hi = _STAGE_SPAN.get(stage, _STAGE_SPAN["predict"])
    words = {"worker": "starting the worker", "load": "loading the weights", "predict": "running UniK3D",
             "build": "building objects"}.get(stage, f"running UniK3D ({stage})")
    overall = lo + (hi - lo) * fraction
    count = int(getattr(job, "count", 1) or 1)
    if count > 1:
        index = max(int(job.index), 0)
        return f"UniK3D: photo {index + 1} of {count} ({job.name}): {words}", (index + overall) / count
    return f"UniK3D: {words}", overall


# -- the last run's predictions, kept so that "Adjust Last Operation" rebuilds without the network --
# A prediction holds every pixel's ray and distance (hundreds of MB for a 12 MP photo), so a
# batch keeps its photos' predictions only up to a budget; the others run the network again.
CACHE_BUDGET = 2 * 1024 ** 3
_CACHE: dict[tuple, tuple[str, dict | None]] = {}   # cache key → (the .npz kept, the load reply)
_CACHE_DIR: list[str] = []
_TARGETS = itertools.count()


def cache_key(kwargs: dict[str, Any]) -> tuple | None:
    """Identity of a request's prediction; None when it can't be trusted to repeat (an image or a
    scene camera that may have been edited since)."""
    image, camera = kwargs["image"], kwargs["camera"]
    if not isinstance(image, str) or not (camera is None or isinstance(camera, str)):
        return None
    stamps = []
    for path in (image, camera):
        try:
            stamps.append(os.stat(path).st_mtime_ns if path else 0)
        except OSError:
            return None
    return (image, camera, *stamps, kwargs["resolution_level"], kwargs["weights"], kwargs["device"],
            kwargs.get("precision", "exact"))


def _folder() -> str:
    if not _CACHE_DIR or not os.path.isdir(_CACHE_DIR[0]):
        _CACHE_DIR[:] = [tempfile.mkdtemp(prefix="unik3d_last_")]
    return _CACHE_DIR[0]


def cache_target() -> str:
    """A new file name in the cache folder for a prediction to be kept."""
    return os.path.join(_folder(), f"incoming_{next(_TARGETS)}.npz")


def _drop(key: tuple) -> None:
    path = _CACHE.pop(key, ("", None))[0]
    if path:
        try:
            os.remove(path)
        except OSError:
            pass


def plan_cache(requests: list[dict[str, Any]]) -> tuple[list[str | None], list[dict | None], list[str | None]]:
    """For a run of these requests (one per photo): the kept prediction of each, or None, the
    load reply it was made with, and where to keep the new prediction of each that has none
    (None: not worth keeping). What an earlier run with other photos kept is let go."""
    keys = [cache_key(k) for k in requests]
    for key in list(_CACHE):
        if key not in keys:
            _drop(key)
    cached = [cached_prediction(k) for k in requests]
    replies = [_CACHE.get(key, ("", None))[1] if path else None for key, path in zip(keys, cached)]
    keep = [cache_target() if key is not None and path is None else None for key, path in zip(keys, cached)]
    return cached, replies, keep


def remember(kwargs: dict[str, Any], kept: str | None, reply: dict | None = None) -> None:
    """Keep the prediction written to `kept` for requests like `kwargs` (within the budget),
    with the worker's load reply it was made with."""
    key = cache_key(kwargs)
    if not kept or not os.path.isfile(kept):
        return
    used = sum(os.path.getsize(p) for k, (p, _) in _CACHE.items() if k != key and os.path.isfile(p))
    if key is None or used + os.path.getsize(kept) > CACHE_BUDGET:
        os.remove(kept)
        return
    _drop(key)
    dest = os.path.join(os.path.dirname(kept), f"kept_{next(_TARGETS)}.npz")
    os.replace(kept, dest)
    _CACHE[key] = (dest, dict(reply) if reply else None)


def remember_all(requests: list[dict[str, Any]], keep: list[str | None], made: list,
                 replies: list[dict | None] | None = None) -> None:
    """After a run: keep what the photos that were made wrote; remove what the others left."""
    replies = replies if replies is not None else [None] * len(requests)
    for kwargs, kept, result, reply in zip(requests, keep, made, replies):
        if kept and result is not None:
            remember(kwargs, kept, reply)
        elif kept and os.path.isfile(kept):
            os.remove(kept)


def cached_prediction(kwargs: dict[str, Any]) -> str | None:
    key = cache_key(kwargs)
    path = _CACHE.get(key, ("", None))[0] if key is not None else ""
    return path if path and os.path.isfile(path) else None


def clear_cache() -> None:
    _CACHE.clear()
    while _CACHE_DIR:
        shutil.rmtree(_CACHE_DIR.pop(), ignore_errors=True)
