"""The pipeline as scripts see it: image → UniK3D prediction (in the worker) → rig in the scene.

* `reconstruct_image(image, ...)`: blocking, for scripts and the CLI.
* `build_from_prediction(pred, name, outputs, ...)` (build.py): no worker; builds the objects.
* `ReconstructJob` (job.py): the same as `reconstruct_image`, non-blocking, for the operator.
* `ReconstructOptions` (options.py): what a run is asked to do; its fields are the keyword
  options of `reconstruct_image` and `ReconstructJob`.

Everything the user passes is checked before the scene is touched (validate.py), so bad input
leaves it exactly as it was; if building fails halfway, whatever was created is removed again.
"""
from __future__ import annotations

import os
from typing import Any, Callable

import bpy

from ..prediction import Prediction
from ..validate import ALL_OUTPUTS, OUTPUTS
from .build import Reconstruction, build_from_prediction
from .job import Progress, ReconstructJob
from .options import ReconstructOptions

__all__ = ["ALL_OUTPUTS", "DEMO_NOTE", "OUTPUTS", "Reconstruction", "ReconstructJob", "ReconstructOptions",
           "build_from_prediction", "demo_note", "reconstruct_image"]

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
