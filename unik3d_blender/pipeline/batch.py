"""Several photos in one go: each its own collection, exactly as a run of that photo alone makes
it, with the same options, and the worker and its model loaded once for all of them.

`BatchJob` runs one `ReconstructJob` after another; the worker registry hands each the worker
the one before left running, with its weights loaded. Non-blocking, for a modal operator:
`start()`, then `poll()` from its timer (a photo whose prediction is in is built inside `poll()`,
on the main thread, once the next photo has gone to the worker, so that the network runs while
Blender builds), `cancel()` at any time: the photo in progress is removed, finished ones stay.
Blocking (scripts, the command line): `run()`, the same steps in a loop.

A photo that cannot be used: with `skip_unreadable`, a photo whose own input fails (a missing,
empty or corrupt file, a prediction with nothing to build) is named in `skipped` and the rest go
on; without it, the files are checked before any work and any failure stops the batch. What is
common to every photo (options, camera, interpreter) is checked once, first, either way. A
failure of the worker itself (it cannot start or load the weights, or it dies) stops the batch.
When `run()` stops it takes back everything it built, so the file is as it was; a modal batch
that stops keeps its finished photos (the operator's one undo step then holds them).

Side by side: each rig that stays level is moved along world X, clear of the ones before
(`layout/row.py`, measured on what was built); a rig standing on its floor stays where the floor
puts it. The scene's render
size is the first photo's, as its camera is the one that becomes the scene camera.
"""
from __future__ import annotations

import functools
import os
import time
from typing import Any, Callable, Sequence

import bpy
import numpy as np

from .. import validate
from ..camera import rig
from ..errors import AddonError
from ..layout import placement, row
from ..worker import client as worker_client
from .build import Reconstruction
from .cleanup import RENDER_SETTINGS, Rollback
from .job import Progress, ReconstructJob
from .options import ReconstructOptions

OnPhoto = Callable[[int, int, str], None]   # (index from 0, count, the photo's file name)
OnBuilt = Callable[[int, Any], None]   # (index from 0, its Reconstruction); Any: a module-level
# alias holding the class itself makes Blender 4.2 crash as it exits
PhotoProgress = Callable[[int, str, float], None]   # (the photo's index, stage, fraction)
POLL_SECONDS = 0.01                         # how often a blocking run looks for the worker's messages


class BatchResult(list):
    """One entry per photo, in the order given: its `Reconstruction`, or None for a photo that
    was skipped (`skipped`: (photo's file name, its one-line error) pairs) or not reached.
    `stopped` says why the batch ended early ("cancelled", or the worker's error), "" when it
    ran to the end."""

    def __init__(self, count: int) -> None:
        super().__init__([None] * count)
        self.skipped: list[tuple[str, str]] = []
        self.stopped = ""

    @property
    def made(self) -> list[Reconstruction]:
        return [r for r in self if r is not None]


def photo_label(image: Any) -> str:
    """How messages name a photo: its file name, or the image datablock's name."""
    if isinstance(image, bpy.types.Image):
        return image.name
    return os.path.basename(os.fspath(image)) or os.fspath(image)


def naming(photo: str, message: str) -> str:
    """A photo's error as one line that names the photo (most errors start with its path)."""
    return message if photo in message else f"{photo}: {message}"


def _x_extent(made: Reconstruction) -> tuple[float, float]:
    """The world-X extent of a reconstruction's mesh, points and ray fan as built (row.py)."""
    rig_obj = made["rig"]
    xs = [np.zeros(0)]
    for key in ("mesh", "points", "rays"):
        obj = made.get(key)
        positions = getattr(obj, "data", None) and obj.data.attributes.get("position")
        if positions is None:
            continue
        co = np.empty(len(positions.data) * 3, np.float32)
        positions.data.foreach_get("vector", co)
        xs.append(row.world_x(co.reshape(-1, 3), np.array(obj.matrix_world, np.float64)))
    return row.x_extent(np.concatenate(xs), float(rig_obj.matrix_world.translation.x))


class BatchJob:
    """Several reconstructions, one after another. Construct (checks everything it can, touches nothing),
    then `run()` or `start()` + `poll()` until it is no longer "running"; the photos' results are
    in `result` (a `BatchResult`). Per photo, `predictions` gives one to build from (no network):
    a `Prediction`, its file, or a function that returns it, called when that photo's turn comes
    (so that a batch from files holds no more than two in memory); with `load_replies` the
    worker's load reply it was made with (so the rig records the weights, precision and demo model
    as when it was predicted), `keep` a file to keep a new prediction in, and `photo_options`
    option fields of that photo's own (a passes file, say); `replies` holds each photo's load
    reply once made. `check(prediction)`: the caller's refusals, run on each photo's prediction
    before it is built (as for `reconstruct_image`). `photo_progress(index, stage, fraction)`,
    when given, replaces `progress` with a call that says which photo it is about (a photo is
    built while the next one is predicted). `on_built(index, made)`: called as each photo is
    built, where a run of its own leaves it (before it is moved along the row), to write files of
    it; an AddonError from it stops the batch (`run()` then takes back all it built)."""

    def __init__(self, images: Sequence[Any], *, camera: Any = None, scene: bpy.types.Scene | None = None,
                 progress: Progress | None = None, on_photo: OnPhoto | None = None,
                 predictions: Sequence[Any] | None = None, load_replies: Sequence[dict | None] | None = None,
                 keep: Sequence[str | None] | None = None,
                 photo_options: Sequence[dict | None] | None = None,
                 check: Callable[[Any], None] | None = None, photo_progress: PhotoProgress | None = None,
                 on_built: OnBuilt | None = None,
                 skip_unreadable: bool = False, side_by_side: bool = True,
                 options: ReconstructOptions | None = None, **option_fields: Any) -> None:
        if isinstance(images, (str, os.PathLike, bpy.types.Image)):
            images = [images]
        self.images = list(images)
        if not self.images:
            raise AddonError("no photos to reconstruct")
        opts = ReconstructOptions.make(options, **option_fields)
        if opts.keep_prediction is not None and len(self.images) > 1:
            raise AddonError("keep_prediction names one file: for several photos keep each "
                             "prediction with `keep` (one path per photo)")
        rig.check_supported(opts.exact_rig)
        self.predictions = self._per_photo(predictions, "predictions")
        self.keep = self._per_photo(keep, "keep")
        self.photo_options = [dict(o or {}) for o in self._per_photo(photo_options, "photo_options")]
        for fields, kept in zip(self.photo_options, self.keep):
            if kept is not None:
                fields["keep_prediction"] = kept
        self.replies: list[dict | None] = self._per_photo(load_replies, "load_replies")
        # What every photo shares is checked once, here, so that a photo's own failure later
        # can only be about that photo.
        if camera is not None and not isinstance(camera, (bpy.types.Object, bpy.types.Camera)):
            camera = validate.load_camera_json(camera)
        if isinstance(camera, bpy.types.Object) and camera.type != "CAMERA":
            raise AddonError(f"{camera.name}: not a camera object")
        if opts.python is None and any(p is None for p in self.predictions):
            opts = ReconstructOptions.make(opts, python=worker_client.default_python(opts.runtime_dir))
        self.options, self.camera, self.scene = opts, camera, scene
        self.progress = progress or (lambda stage, fraction: None)
        self.photo_progress, self.check, self.on_built = photo_progress, check, on_built
        self.on_photo = on_photo or (lambda index, count, name: None)
        self.skip_unreadable = bool(skip_unreadable)
        self.side_by_side = bool(side_by_side)
        self.result = BatchResult(len(self.images))
        self._unusable: set[int] = set()
        self._skipped_at: list[int] = []
        for i, image in enumerate(self.images):
            if isinstance(image, (str, os.PathLike)):
                try:
                    self.images[i] = validate.check_image_path(image)
                except AddonError as exc:
                    if not self.skip_unreadable:
                        raise
                    self._skip(i, str(exc))
        self.state = "new"          # new → running → done | stopped | cancelled
        self.index = -1             # the photo in progress (or last reached)
        self.current: ReconstructJob | None = None
        self._row = row.Row()
        self._render_size: dict | None = None

    def _per_photo(self, values: Sequence[Any] | None, what: str) -> list:
        if values is None:
            return [None] * len(self.images)
        values = list(values)
        if len(values) != len(self.images):
            raise AddonError(f"{what}: {len(values)} given for {len(self.images)} photos")
        return values

    # -- what the UI shows ---------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self.images)

    @property
    def name(self) -> str:
        """The file name of the photo in progress (or the last one reached)."""
        return photo_label(self.images[max(self.index, 0)])

    @property
    def stage(self) -> str:
        return self.current.stage if self.current is not None else ""

    @property
    def fraction(self) -> float:
        return self.current.fraction if self.current is not None else 0.0

    @property
    def error(self) -> str | None:
        return self.result.stopped or None

    # -- one photo ---------------------------------------------------------------------------------
    def _job(self, i: int) -> ReconstructJob:
        fields = self.photo_options[i]
        opts = ReconstructOptions.make(self.options, **fields) if fields else self.options
        self.index = i
        self.on_photo(i, self.count, photo_label(self.images[i]))
        progress = self.progress if self.photo_progress is None else functools.partial(self.photo_progress, i)
        prediction = self.predictions[i]
        if callable(prediction):
            prediction = prediction()
        job = ReconstructJob(self.images[i], camera=self.camera, scene=self.scene, progress=progress,
                             prediction=prediction, options=opts, check=self.check)
        if job.prediction is not None and self.replies[i] is not None:
            job.load_reply = dict(self.replies[i])
        return job

    def _skip(self, i: int, message: str) -> None:
        """Leave photo `i` out; `result.skipped` stays in the photos' order."""
        self._unusable.add(i)
        at = sum(1 for k in self._skipped_at if k < i)
        self._skipped_at.insert(at, i)
        self.result.skipped.insert(at, (photo_label(self.images[i]), message))

    @staticmethod
    def _own_fault(job: ReconstructJob | None, starting: bool) -> bool:
        """Whether a photo's failure was its own (skip it) rather than the worker's (stop)."""
        if job is None:                 # its job could not be made: only its image is left to blame
            return True
        worker = job.worker
        if worker is not None:          # the worker is up with the weights: the photo failed
            return worker.alive() and worker.is_loaded(job.options.load_settings)
        # No worker: built from a given prediction, or (non-blocking start) its pixels or
        # camera rays could not be prepared, which comes before the worker is asked.
        return job.prediction is not None or (starting and job.request is None)

    def _failed(self, i: int, job: ReconstructJob | None, message: str, starting: bool) -> bool:
        """Record a photo's failure; True when the batch goes on without it."""
        if self.skip_unreadable and self._own_fault(job, starting):
            self._skip(i, message)
            return True
        self._stop(i, message)
        return False

    def _stop(self, i: int, message: str) -> None:
        """End the batch on photo `i`'s failure (the next photo, already started, is cancelled)."""
        self.result.stopped = naming(photo_label(self.images[i]), message)
        self.state = "stopped"
        if self.current is not None:    # the next one, already started
            self.current.cancel()
            self.current = None

    def _done(self, i: int, job: ReconstructJob, made: Reconstruction) -> None:
        if self.on_built is not None:
            try:
                self.on_built(i, made)
            except AddonError as exc:
                self._stop(i, str(exc))
                return
        if self.side_by_side:
            extent = _x_extent(made)
            if made.align == "floor":
                self._row.occupy(extent)
            else:
                dx = self._row.shift(extent)
                if dx:
                    placement.shift_rig(made["rig"], dx)
        job.prediction = None           # a prediction is large: hold one at a time
        self.replies[i] = job.load_reply
        self._keep_first_render_size()
        self.result[i] = made

    def _keep_first_render_size(self) -> None:
        """A build sets the render size to its photo's; in a batch the first photo's stays (its
        camera is the one that becomes the scene camera when there was none)."""
        render = (self.scene or bpy.context.scene).render
        if self._render_size is None:
            self._render_size = {key: getattr(render, key) for key in RENDER_SETTINGS}
        else:
            for key, value in self._render_size.items():
                setattr(render, key, value)

    def _todo(self) -> list[int]:
        return [i for i in range(self.index + 1, self.count) if i not in self._unusable]

    # -- blocking ----------------------------------------------------------------------------------
    def run(self) -> BatchResult:
        """Every photo, one after another; returns `result`. Raises AddonError when the batch
        stops (without `skip_unreadable`: on any photo's failure), after taking back all it built."""
        rollback = Rollback(self.scene or bpy.context.scene)
        try:
            self.start()
            while self.poll() == "running":
                time.sleep(POLL_SECONDS)
            if self.state == "stopped":
                raise AddonError(self.result.stopped)
        except BaseException:
            self.cancel()
            rollback.undo()
            raise
        return self.result

    # -- non-blocking ------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the first photo and return at once (AddonError when the batch stops before
        anything is built: the worker cannot be started, or a photo fails without
        `skip_unreadable`)."""
        self.state = "running"
        self._advance()
        if self.state == "stopped":
            raise AddonError(self.result.stopped)

    def _advance(self) -> None:
        """Start the next photo that can be started; "done" when none is left."""
        for i in self._todo():
            job = None
            try:
                job = self._job(i)
                job.start()
            except AddonError as exc:
                if self._failed(i, job, str(exc), starting=True):
                    continue
                return
            self.current = job
            return
        self.current = None
        self.state = "done"

    def poll(self) -> str:
        """Handle what the worker sent. A photo whose prediction is in is built here, after the
        next photo has gone to the worker (which predicts it meanwhile). Returns the state:
        "running", then "done", "stopped" or "cancelled"."""
        if self.state != "running" or self.current is None:
            return self.state
        job, i = self.current, self.index
        state = job.poll()
        if state in ("loading", "predicting"):
            return self.state
        self.current = None
        if state != "ready":
            if self._failed(i, job, job.error or f"reconstruction {state}", starting=False):
                self._advance()
            return self.state
        self._advance()
        try:
            made = job.finish()
        except AddonError as exc:
            self._failed(i, job, str(exc), starting=False)
        else:
            self._done(i, job, made)
        return self.state

    def cancel(self) -> None:
        """Stop now: the photo in progress is removed (its worker killed), finished ones stay."""
        job, self.current = self.current, None
        if job is not None:
            job.cancel()
        if self.state in ("new", "running"):
            self.state = "cancelled"
            self.result.stopped = "cancelled"
