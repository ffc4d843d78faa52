"""The pipeline as scripts see it: image → UniK3D prediction (in the worker) → rig in the scene.

* `reconstruct_image(image, ...)`: blocking, for scripts and the CLI.
* `reconstruct_images([...], ...)`: several photos, one collection each, the model loaded once
  (batch.py).
* `build_from_prediction(pred, name, outputs, ...)` (build.py): no worker; builds the objects.
* `ReconstructJob` (job.py): the same as `reconstruct_image`, non-blocking, for the operator.
* `ReconstructOptions` (options.py): what a run is asked to do; its fields are the keyword
  options of `reconstruct_image` and `ReconstructJob`.

Everything the user passes is checked before the scene is touched (validate.py), so bad input
leaves it exactly as it was; if building fails halfway, whatever was created is removed again.
"""
from __future__ import annotations

import os
from typing import Any, Callable, Iterable

import bpy

from ..errors import AddonError
from ..prediction import Prediction
from ..validate import ALL_OUTPUTS, OUTPUTS
from . import photos
from .batch import BatchJob, BatchResult, OnPhoto
from .build import Reconstruction, build_from_prediction
from .job import Progress, ReconstructJob, image_name
from .options import ReconstructOptions

__all__ = ["ALL_OUTPUTS", "DEMO_NOTE", "OUTPUTS", "BatchJob", "BatchResult", "Reconstruction", "ReconstructJob",
           "ReconstructOptions", "build_from_prediction", "demo_note", "reconstruct_image", "reconstruct_images"]

DEMO_NOTE = ("used the bundled DEMO model (small, trained on synthetic scenes only; its camera "
             "estimate is not reliable): for real photos choose an official UniK3D checkpoint "
             "(non-commercial licence) in the preferences or with --weights")


def demo_note(made: Reconstruction) -> str | None:
    """The warning to show when a reconstruction ran on the bundled demo model, else None."""
    return DEMO_NOTE if made.demo else None


def reconstruct_image(image: str | os.PathLike | bpy.types.Image, *, camera: Any = None,
                      scene: bpy.types.Scene | None = None, progress: Progress | None = None,
                      prediction: Prediction | str | os.PathLike | None = None,
                      options: ReconstructOptions | None = None,
                      check: Callable[[Prediction], None] | None = None,
                      **option_fields: Any) -> Reconstruction:
    """Reconstruct one image into a new collection; returns the created datablocks by role.

    `image`: a file path or an image datablock (packed/generated ones are sent as pixels).
    `camera`: None (the model predicts the camera), a Blender camera object (its rays condition
    the model), or a `{"name", "params"}` dict / JSON path. `prediction`: skip the worker and
    build from this Prediction or .npz. The options — `weights`, `resolution_level`, `outputs`
    (may add "rays", the ray fan), `python`, `device`, `allow_network`, `mesh_step`,
    `points_step`, `max_stretch`, `exact_rig` ("auto", "always" or "never"), `ray_map_dir`,
    `keep_prediction`, `runtime_dir`, `align` ("auto", "floor" or "level": stand the rig on the
    floor found in the prediction), `scale` (a factor about the camera) — are given as keywords
    or as a `ReconstructOptions`. `check(prediction)`: the caller's own refusals (AddonError),
    run on the prediction before anything is built. Without `python`, the worker runs in the managed runtime in
    `runtime_dir` (default: the add-on's user folder). Raises AddonError (one line) for any bad
    input."""
    job = ReconstructJob(image, camera=camera, scene=scene, progress=progress, prediction=prediction,
                         options=options, check=check, **option_fields)
    return job.run()


def reconstruct_images(images: Iterable[str | os.PathLike | bpy.types.Image] | str | os.PathLike, *,
                       camera: Any = None, scene: bpy.types.Scene | None = None,
                       progress: Progress | None = None, on_photo: OnPhoto | None = None,
                       skip_unreadable: bool = False, side_by_side: bool = True,
                       options: ReconstructOptions | None = None, **option_fields: Any) -> BatchResult:
    """Reconstruct several photos, each into its own collection exactly as `reconstruct_image`
    makes it with the same options, the worker and its model loaded once. Returns one entry per
    photo, in order (a `BatchResult`, a list of `Reconstruction`).

    `images`: files and image datablocks; a folder stands for its photos and a glob pattern for
    the files it matches (natural order). `camera`, the options and `progress` (called per photo)
    as for `reconstruct_image`; `on_photo(index, count, name)` as each photo starts.
    `keep_prediction`, for several photos, names a folder: each prediction is kept there as
    `<photo name>.npz` (numbered .001, ... like the collections when two photos share a name).
    Bad input is refused before any work; a photo that fails later stops the batch and takes
    back everything built, unless `skip_unreadable`: the photo is then left out (its entry is
    None, its name and reason in `result.skipped`). `side_by_side`: rigs that stay level are laid
    out along world X instead of all at the origin (floor-aligned ones stay on their floor)."""
    if isinstance(images, (str, os.PathLike)):
        images = [images]
    paths = photos.expand(images)
    opts = ReconstructOptions.make(options, **option_fields)
    keep = None
    if opts.keep_prediction is not None and (len(paths) > 1 or os.path.isdir(opts.keep_prediction)):
        folder = opts.keep_prediction
        if not os.path.isdir(folder):
            raise AddonError(f"{folder}: keep_prediction for several photos must be an existing folder")
        names = photos.unique_names(image_name(p) for p in paths)
        keep = [os.path.join(folder, f"{name}.npz") for name in names]
        opts = ReconstructOptions.make(opts, keep_prediction=None)
    batch = BatchJob(paths, camera=camera, scene=scene, progress=progress, on_photo=on_photo, keep=keep,
                     skip_unreadable=skip_unreadable, side_by_side=side_by_side, options=opts)
    return batch.run()
