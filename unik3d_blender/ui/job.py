"""From the operator's choices to a `ReconstructJob`, checked before anything changes.

The job itself (worker, load, predict, build) lives in `job.py`; here are only the UI's
concerns: which image and camera the user meant, the preferences, a status line, and the last
prediction kept so that "Adjust Last Operation" rebuilds without running the network again.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from typing import Any

import bpy

from .. import choices
from ..errors import AddonError

# What the worker decodes (8/16-bit images). Float EXR/HDR files are not offered: they can be
# reconstructed as an image datablock (Blender decodes them), not as files (validate.py).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".tga")

# Worker stages → (start, end) of the overall progress bar.
_STAGE_SPAN = {"worker": (0.0, 0.05), "load": (0.05, 0.15), "predict": (0.15, 0.9), "build": (0.9, 1.0)}


def job_kwargs(context, props: Any, *, resolution_level: int = -1,
               settings: dict | None = None) -> dict[str, Any]:
    """Keyword arguments for `ReconstructJob` / `reconstruct_image` from the reconstruct choices
    on `props` (the operator, or the sidebar's settings: `operators.RECONSTRUCT_PROPS`) and the
    preferences (`settings`, default: this add-on's); AddonError on the first problem.

    Only looks things up: no Blender data is created or changed here."""
    from .settings import get_settings, resolve_python, resolve_weights
    settings = settings if settings is not None else get_settings(context)
    source, filepath, image, camera, camera_json = (props.source, props.filepath, props.image, props.camera,
                                                    props.camera_json)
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
        target = os.path.abspath(bpy.path.abspath(filepath))
    cam: Any = None
    if camera == 'SCENE':
        cam = context.scene.camera
        if cam is None or cam.type != 'CAMERA':
            raise AddonError("The scene has no camera to condition on: add one, or let UniK3D predict it")
    elif camera == 'JSON':
        if not camera_json:
            raise AddonError("No camera file chosen: pick a camera .json")
        cam = os.path.abspath(bpy.path.abspath(camera_json))
    weights, allow_network = resolve_weights(settings)
    level = settings["resolution_level"] if resolution_level < 0 else resolution_level
    align = settings.get("align", "AUTO") if props.align == 'DEFAULT' else props.align
    return {"image": target, "weights": weights, "camera": cam, "resolution_level": int(level),
            "outputs": outputs, "python": resolve_python(settings), "device": settings["device"],
            "precision": settings["precision"], "allow_network": allow_network,
            "mesh_step": int(props.mesh_step) or None, "exact_rig": props.exact_rig,
            "align": choices.from_identifier(align, choices.ALIGN)}


def status(job) -> tuple[str, float]:
    """(one status line, overall fraction 0–1) for a running `ReconstructJob`."""
    stage = getattr(job, "stage", "") or "worker"
    fraction = min(max(float(getattr(job, "fraction", 0.0) or 0.0), 0.0), 1.0)
    lo, hi = _STAGE_SPAN.get(stage, _STAGE_SPAN["predict"])
    words = {"worker": "starting the worker", "load": "loading the weights", "predict": "running UniK3D",
             "build": "building objects"}.get(stage, f"running UniK3D ({stage})")
    return f"UniK3D: {words}", lo + (hi - lo) * fraction


# -- the last prediction, kept so that "Adjust Last Operation" rebuilds without the network -------
_CACHE: dict[str, Any] = {"key": None, "path": ""}
_CACHE_DIR: list[str] = []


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


def cache_target() -> str:
    if not _CACHE_DIR:
        _CACHE_DIR.append(tempfile.mkdtemp(prefix="unik3d_last_"))
    return os.path.join(_CACHE_DIR[0], "incoming.npz")


def remember(kwargs: dict[str, Any], kept: str) -> None:
    key = cache_key(kwargs)
    if key is None or not os.path.isfile(kept):
        return
    dest = os.path.join(os.path.dirname(kept), "last.npz")
    os.replace(kept, dest)
    _CACHE["key"], _CACHE["path"] = key, dest


def cached_prediction(kwargs: dict[str, Any]) -> str | None:
    key = cache_key(kwargs)
    if key is not None and key == _CACHE["key"] and os.path.isfile(_CACHE["path"]):
        return _CACHE["path"]
    return None


def clear_cache() -> None:
    _CACHE["key"], _CACHE["path"] = None, ""
    while _CACHE_DIR:
        shutil.rmtree(_CACHE_DIR.pop(), ignore_errors=True)
