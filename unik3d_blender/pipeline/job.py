"""One reconstruction as a job: the worker's hello, weight loading and prediction, then the build.

`run()` does it all, blocking (scripts, the CLI); `start()` + `poll()` from a modal operator's
timer + `finish()` on the main thread does the same without ever waiting on the worker (the
states: new → loading → predicting → ready | failed | cancelled, then done). `cancel()` kills
the worker. Everything the caller passes is checked in the constructor, before anything changes.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from typing import Any, Callable

import bpy
import numpy as np

from .. import validate
from ..camera import rig
from ..camera.rays import camera_rays
from ..errors import AddonError
from ..geometry.materials import image_pixels_u8
from ..prediction import Prediction
from ..worker import client as worker_client
from ..worker.protocol import check_ok, take_reply
from . import build, transfer
from .options import ReconstructOptions
from .prebuild import prebuild

Progress = Callable[[str, float], None]


def image_name(image: Any) -> str:
    """The name a reconstruction of `image` (a path or a datablock) is given."""
    if isinstance(image, bpy.types.Image):
        base = image.name
    else:
        base = os.path.basename(os.fspath(image))
    stem, ext = os.path.splitext(base)
    return (stem if ext and stem else base) or "UniK3D"


def _datablock_file(img: bpy.types.Image) -> str | None:
    """The file on disk an image datablock shows unchanged, or None (packed, generated, edited)."""
    if img.packed_file is not None or img.source != "FILE" or img.is_dirty:
        return None
    path = bpy.path.abspath(img.filepath, library=img.library) if img.filepath else ""
    return os.path.abspath(path) if path and os.path.isfile(path) else None


def _image_size(path: str) -> tuple[int, int]:
    """(width, height) as Blender reads the file (used to size a camera's rays)."""
    img = bpy.data.images.load(path, check_existing=False)
    try:
        w, h = img.size
    finally:
        bpy.data.images.remove(img)
    if w == 0 or h == 0:
        raise AddonError(f"{path}: Blender cannot read this image's size to condition on a camera")
    return int(w), int(h)


def _is_photo(pixels: np.ndarray) -> bool:
    return pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.dtype == np.uint8


class ReconstructJob:
    """One reconstruction. Construct (validates everything, touches nothing), then either `run()`
    (blocking) or `start()` + `poll()` until done + `finish()`. `cancel()` at any time."""

    def __init__(self, image: str | os.PathLike | bpy.types.Image, *, camera: Any = None,
                 scene: bpy.types.Scene | None = None, progress: Progress | None = None,
                 prediction: Prediction | str | os.PathLike | None = None,
                 options: ReconstructOptions | None = None,
                 check: Callable[[Prediction], None] | None = None, **option_fields: Any) -> None:
        self.options = opts = ReconstructOptions.make(options, **option_fields)
        self.check = check          # the caller's own refusals, on the prediction, before the build
        rig.check_supported(opts.exact_rig)
        self.progress = progress or (lambda stage, fraction: None)
        self.scene = scene
        self.datablock: bpy.types.Image | None = None
        self.image_path: str | None = None
        if isinstance(image, bpy.types.Image):
            self.datablock = image
            self.image_path = _datablock_file(image)
            if self.image_path is None:
                w, h = image.size
                if w == 0 or h == 0:
                    raise AddonError(f"image {image.name!r} has no pixels (missing file or unsupported format)")
        elif isinstance(image, (str, os.PathLike)):
            self.image_path = validate.check_image_path(image)
        else:
            raise AddonError(f"image must be a file path or an image datablock, got {type(image).__name__}")
        self.name = image_name(image)
        self.camera_obj = None
        self.camera_dict = None
        if camera is not None:
            if isinstance(camera, bpy.types.Object):
                if camera.type != "CAMERA":
                    raise AddonError(f"{camera.name}: not a camera object")
                self.camera_obj = camera
            elif isinstance(camera, bpy.types.Camera):
                self.camera_obj = camera
            else:
                self.camera_dict = validate.load_camera_json(camera)
        self.prediction: Prediction | None = None
        if prediction is not None:
            self.prediction = prediction if isinstance(prediction, Prediction) else Prediction.load(prediction)
        self.python = opts.python or (None if self.prediction is not None
                                      else worker_client.default_python(opts.runtime_dir))
        self.worker: worker_client.Worker | None = None
        self.tmpdir: str | None = None
        self.request: dict | None = None
        self.state = "new"          # new → loading → predicting → ready | failed | cancelled | done
        self.stage, self.fraction = "", 0.0
        self.error: str | None = None
        self.load_reply: dict | None = None
        self.predict_reply: dict | None = None
        self.sample_request: dict | None = None
        self.sample_reply: dict | None = None
        self.decoded: np.ndarray | None = None   # the worker's decoded photo (its "image" event)
        self._pending_id: int | None = None
        self._phase = ""            # which reply is awaited: "hello", "load", "predict" or "sample"
        self.timings: dict[str, float] = {}
        self._t0 = time.perf_counter()
        self.prebuilt = None            # prebuild.Prebuilt, made while the network runs
        self.prebuild_error: str | None = None

    # -- preparation -------------------------------------------------------------------------------
    def _prepare_request(self) -> dict:
        self.tmpdir = tempfile.mkdtemp(prefix="unik3d_")
        if self.image_path is not None:
            image_arg = self.image_path
            size = None
        else:
            pixels = image_pixels_u8(self.datablock)
            image_arg = os.path.join(self.tmpdir, "image.npy")
            np.save(image_arg, pixels)
            size = (pixels.shape[1], pixels.shape[0])
        rays_arg = None
        if self.camera_obj is not None:
            if size is None:
                size = tuple(self.datablock.size) if self.datablock is not None else _image_size(self.image_path)
            data = self.camera_obj.data if isinstance(self.camera_obj, bpy.types.Object) else self.camera_obj
            rays = np.asarray(camera_rays(data, int(size[0]), int(size[1])), np.float32)
            rays_arg = os.path.join(self.tmpdir, "rays.npy")
            np.save(rays_arg, rays)
        # The worker holds the prediction and sends the pixels the build reads (transfer.py);
        # the full-size file is only written when it is to be kept, or when the compositing
        # passes are asked for: they are every pixel of the plate.
        keep = self.options.keep_prediction
        whole = bool(self.options.passes)
        out = os.path.abspath(keep) if keep else (os.path.join(self.tmpdir, "prediction.npz") if whole else None)
        return {"cmd": "predict", "image": image_arg, "camera": self.camera_dict, "rays": rays_arg,
                "resolution_level": self.options.resolution_level, "hold": not whole, "out": out,
                "decoded": os.path.join(self.tmpdir, "decoded.npy"),
                "display": os.path.join(self.tmpdir, "display.jpg")}

    def _set_progress(self, stage: str, fraction: float) -> None:
        self.stage, self.fraction = stage, float(fraction)
        self.progress(stage, float(fraction))

    def _on_event(self, msg: dict) -> None:
        if msg.get("event") == "progress":
            self._set_progress(str(msg.get("stage", "")), float(msg.get("fraction", 0.0)))
        elif msg.get("event") == "image" and self.request is not None:
            self._prebuild(msg.get("path"), msg.get("as_stored") is True, msg.get("display"))

    def _prebuild(self, path: Any, as_stored: bool = False, display: Any = None) -> None:
        """The worker has decoded the image and starts its network: build what does not need the
        prediction now (see prebuild.py). Any problem here only costs the overlap: the build
        after the prediction then makes everything itself."""
        if self.prebuilt is not None or path != self.request.get("decoded"):
            return
        t = time.perf_counter()
        try:
            pixels = np.load(path, allow_pickle=False)
            self.decoded = pixels if _is_photo(pixels) else None
            h, w = pixels.shape[:2]
            # The user's own datablock is shown when it has the decoded size (see _reusable_image).
            reuse = self.datablock is not None and tuple(self.datablock.size) == (w, h)
            # A plain photo file (the worker's `as_stored`) is packed as it is; a datablock's
            # pixels, or a file Blender would show differently (EXIF rotation, 16-bit, alpha,
            # ...), are packed from the decoded pixels: as the worker's JPEG of them when the
            # photo is large (its `display`), else losslessly.
            image_file = None
            if self.datablock is None and as_stored:
                image_file = self.image_path
            elif display is not None and display == self.request.get("display") and os.path.isfile(display):
                image_file = display
            self.prebuilt = prebuild(pixels, self.name, self.options.outputs, mesh_step=self.options.mesh_step,
                                     points_step=self.options.points_step, pack_image=not reuse,
                                     image_file=image_file)
        except Exception as exc:   # noqa: BLE001  (any failure just means no head start)
            self.prebuild_error = f"{type(exc).__name__}: {exc}"
            self.prebuilt = None
        self.timings["prebuild"] = time.perf_counter() - t

    def _discard_prebuilt(self) -> None:
        if self.prebuilt is not None:
            self.prebuilt.discard()   # tolerant of datablocks already gone (undo)
            self.prebuilt = None

    # -- blocking ----------------------------------------------------------------------------------
    def run(self) -> build.Reconstruction:
        try:
            if self.prediction is None:
                self._set_progress("worker", 0.0)
                t = time.perf_counter()
                self.worker = worker_client.get_worker(self.python, self.options.worker_root)
                self.request = self._prepare_request()
                self._set_progress("load", 0.0)
                self.load_reply = self.worker.ensure_loaded(self.options.load_settings, on_event=self._on_event)
                self.timings["load"] = time.perf_counter() - t
                t = time.perf_counter()
                reply = self.worker.request(self.request, on_event=self._on_event)
                self.timings["predict"] = time.perf_counter() - t
                sample = self._accept_prediction(reply)
                if sample is not None:
                    t = time.perf_counter()
                    self._accept_sample(self.worker.request(sample, on_event=self._on_event))
                    self.timings["transfer"] = time.perf_counter() - t
            self.state = "ready"
            return self.finish()
        except BaseException:
            self._cleanup()
            raise

    # -- non-blocking ------------------------------------------------------------------------------
    def start(self) -> None:
        """Send the first request and return at once. A new worker is only launched here: its
        hello, the weight loading and the prediction all arrive through poll(), so the UI never
        waits (the state reads "loading" with stage "worker" until the worker has said hello)."""
        if self.prediction is not None:
            self.state = "ready"
            return
        try:
            self._set_progress("worker", 0.0)
            self.request = self._prepare_request()
            worker = worker_client.live_worker(self.python, self.options.worker_root)
            if worker is None:
                self.worker = worker_client.Worker(self.python, self.options.worker_root)
                self.worker.launch()
                self._pending_id = self.worker.submit({"cmd": "hello"})
                self._phase = "hello"
                self.state = "loading"
            else:
                self.worker = worker
                self._after_hello()
        except BaseException:
            if self.worker is not None and self.worker.hello is None:
                self.worker.kill()
            self._cleanup()
            raise

    def _after_hello(self) -> None:
        if self.worker.is_loaded(self.options.load_settings):
            self.load_reply = self.worker.load_reply
            self._submit_predict()
        else:
            self._pending_id = self.worker.submit_load(self.options.load_settings)
            self._phase = "load"
            self.state = "loading"
            self._set_progress("load", 0.0)

    def _submit_predict(self) -> None:
        self._pending_id = self.worker.submit(self.request)
        self._phase = "predict"
        self.state = "predicting"
        self._set_progress("predict", 0.0)

    def _fail(self, message: str) -> None:
        self.state, self.error = "failed", message
        self._cleanup()

    def poll(self) -> str:
        """Handle what the worker sent; returns the state ("loading", "predicting", "ready",
        "failed", ...). On "failed", `error` holds the one-line message."""
        if self.state not in ("loading", "predicting"):
            return self.state
        try:
            msg = take_reply(self.worker.poll(), self._pending_id, self._on_event)
        except AddonError as exc:   # the worker died
            worker_client.forget(self.worker)
            self._fail(str(exc))
            return self.state
        if msg is None:
            return self.state
        try:
            if self._phase == "hello":
                self.worker.accept_hello(msg)   # kills the worker and raises on refusal
                worker_client.adopt(self.worker)
                self._after_hello()
            elif self._phase == "load":
                self.worker.loaded_with(check_ok(msg, "to load the weights"))
                self.load_reply = msg
                self._submit_predict()
            elif self._phase == "predict":
                sample = self._accept_prediction(msg)
                if sample is None:
                    self.state = "ready"
                else:
                    self._pending_id = self.worker.submit(sample)
                    self._phase = "sample"
            else:
                self._accept_sample(msg)
                self.state = "ready"
        except AddonError as exc:
            self._fail(str(exc))
        return self.state

    def cancel(self) -> None:
        """Stop now: the worker is killed (the next run starts a fresh one), nothing is built."""
        if self.worker is not None and self.state in ("loading", "predicting"):
            worker_client.forget(self.worker)
        if self.state not in ("done", "failed"):
            self.state = "cancelled"
        self._cleanup()

    # -- common ------------------------------------------------------------------------------------
    def _accept_prediction(self, reply: dict) -> dict | None:
        """Take the predict reply; returns the `sample` request to send next when the worker
        holds the prediction, None when the reply's file is the whole prediction."""
        if not reply.get("ok"):
            raise AddonError(reply.get("error") or "the worker could not make a prediction")
        self.predict_reply = reply
        if not reply.get("held"):
            self.prediction = Prediction.load(reply.get("out") or self.request["out"])
            return None
        size = reply.get("size")
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise AddonError(f"the UniK3D worker sent no usable prediction size ({size!r})")
        w, h = size
        if self.decoded is None or self.decoded.shape[:2] != (h, w):
            self.decoded = self._load_decoded(h, w)
        self.sample_request = transfer.sample_request(
            h, w, self.options, os.path.join(self.tmpdir, "sample.npz"),
            have_image=self.decoded is not None, valid=reply.get("valid") is True)
        return self.sample_request

    def _load_decoded(self, h: int, w: int) -> np.ndarray | None:
        """The decoded photo the worker wrote before its network ran, if it did and it fits."""
        path = (self.request or {}).get("decoded")
        try:
            pixels = np.load(path, allow_pickle=False) if path and os.path.isfile(path) else None
        except (OSError, ValueError):
            return None
        return pixels if pixels is not None and _is_photo(pixels) and pixels.shape[:2] == (h, w) else None

    def _accept_sample(self, reply: dict) -> None:
        self.sample_reply = check_ok(reply, "to send the prediction")
        req = self.sample_request
        t = time.perf_counter()
        self.prediction = transfer.load_sample(
            reply.get("out") or req["out"], req, image=self.decoded,
            source=self.image_path or (self.datablock.name if self.datablock else ""))
        self.timings["read"] = time.perf_counter() - t

    def finish(self) -> build.Reconstruction:
        """Build the objects (main thread) once the state is "ready"."""
        if self.state != "ready" or self.prediction is None:
            raise AddonError(f"reconstruction is not ready ({self.error or self.state})")
        try:
            if self.check is not None:
                self.check(self.prediction)
            t = time.perf_counter()
            meta = {
                "source": self.image_path or (self.datablock.name if self.datablock else None),
                "resolution_level": self.options.resolution_level,
                "weights": (self.load_reply or {}).get("weights"),
                "arch": (self.load_reply or {}).get("arch"),
                "demo_weights": (self.load_reply or {}).get("demo"),
                # What really ran (fast falls back to exact on hardware without it, with a note).
                "precision": (self.load_reply or {}).get("precision"),
                "precision_note": (self.load_reply or {}).get("note"),
                "model_seconds": (self.predict_reply or {}).get("seconds"),
            }
            result = build.build_from_prediction(
                self.prediction, self.name, options=self.options, scene=self.scene,
                image=self._reusable_image(), progress=self.progress, metadata=meta,
                prebuilt=self.prebuilt)
            self.prebuilt = None   # owned (used or removed) by the build, also when it failed
            self.timings["build"] = time.perf_counter() - t
            self.timings["total"] = time.perf_counter() - self._t0
            result.precision = meta["precision"] or (None if self.load_reply is None else self.options.precision)
            result.precision_note = meta["precision_note"]
            result.demo = bool(meta["demo_weights"])
            result.timings = dict(self.timings)
            self.state = "done"
            return result
        finally:
            self._cleanup()

    def _reusable_image(self) -> bpy.types.Image | None:
        """The user's datablock, for the materials and the camera background, when it shows the
        pixels the model saw (same size; a file with an EXIF rotation does not, as Blender
        ignores EXIF): otherwise the prediction's own pixels get packed."""
        img = self.datablock
        if img is None or self.prediction is None:
            return None
        return img if tuple(img.size) == (self.prediction.width, self.prediction.height) else None

    def _cleanup(self) -> None:
        self.decoded = None
        self._discard_prebuilt()
        if self.tmpdir:
            shutil.rmtree(self.tmpdir, ignore_errors=True)
            self.tmpdir = None
