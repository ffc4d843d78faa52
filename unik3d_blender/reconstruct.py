"""Image → UniK3D prediction (in the worker) → camera rig, mesh and point cloud in the scene.

* `build_from_prediction(pred, name, outputs, ...)`: no worker; builds the objects.
* `reconstruct_image(image, ...)`: blocking, for scripts and the CLI.
* `ReconstructJob`: the same, non-blocking (`start()`, then `poll()` from a modal operator's timer,
  then `finish()` on the main thread; `cancel()` kills the worker).

Everything the user passes is checked before the scene is touched, so bad input leaves it
exactly as it was; if building fails halfway, whatever was created is removed again.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Iterable

import numpy as np

import bpy

from . import worker_client
from .errors import AddonError
from .prediction import Prediction

OUTPUTS = ("mesh", "points", "camera")            # the default
# Every output a caller may ask for: "rays" is the ray-fan visual (viewport only), off by default.
ALL_OUTPUTS = OUTPUTS + ("rays",)
Progress = Callable[[str, float], None]

# bpy.data collections by ID type, to undo a half-built reconstruction.
_DATA_BY_TYPE = {
    "OBJECT": "objects", "MESH": "meshes", "POINTCLOUD": "pointclouds", "CAMERA": "cameras",
    "MATERIAL": "materials", "IMAGE": "images", "NODETREE": "node_groups", "COLLECTION": "collections",
}


# -- validation ----------------------------------------------------------------------------------
def check_outputs(outputs: Iterable[str] | str) -> tuple[str, ...]:
    if isinstance(outputs, str):
        outputs = [o for o in outputs.replace(" ", "").split(",") if o]
    out = tuple(dict.fromkeys(str(o).strip().lower() for o in outputs))
    bad = [o for o in out if o not in ALL_OUTPUTS]
    if bad:
        raise AddonError(f"unknown output {bad[0]!r} (choose from {', '.join(ALL_OUTPUTS)})")
    if not out:
        raise AddonError(f"no outputs chosen (choose from {', '.join(ALL_OUTPUTS)})")
    return out


def check_resolution_level(level: Any) -> int:
    try:
        value = int(level)
    except (TypeError, ValueError):
        raise AddonError(f"resolution level must be an integer 0–9, got {level!r}") from None
    if value != level and not (isinstance(level, str) and level.strip().lstrip("-").isdigit()):
        raise AddonError(f"resolution level must be an integer 0–9, got {level!r}")
    if not 0 <= value <= 9:
        raise AddonError(f"resolution level must be 0–9, got {value}")
    return value


def check_image_path(path: str | os.PathLike) -> str:
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if not os.path.exists(path):
        raise AddonError(f"{path}: no such file")
    if os.path.isdir(path):
        raise AddonError(f"{path}: is a directory, not an image")
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise AddonError(f"{path}: cannot read ({exc.strerror})") from None
    if size == 0:
        raise AddonError(f"{path}: empty file, not an image")
    if not os.access(path, os.R_OK):
        raise AddonError(f"{path}: not readable")
    return path


def check_weights(weights: str | os.PathLike | None) -> str | None:
    """Local paths must exist; hub ids ("owner/name" that is not a path) go to the worker."""
    if weights is None or weights == "":
        return None
    text = os.fspath(weights)
    expanded = os.path.abspath(os.path.expanduser(text))
    if os.path.exists(expanded):
        return expanded
    looks_like_hub = (text.count("/") == 1 and not text.startswith((".", "/", "~"))
                      and not os.path.splitext(text)[1])
    if looks_like_hub:
        return text
    raise AddonError(f"{expanded}: weights not found")


def load_camera_json(camera: str | os.PathLike | dict) -> dict:
    """A `{"name", "params"}` camera from a dict or a JSON file, checked for shape."""
    source = "camera"
    if not isinstance(camera, dict):
        path = os.path.abspath(os.fspath(camera))
        source = path
        if not os.path.isfile(path):
            raise AddonError(f"{path}: camera file not found")
        try:
            with open(path, encoding="utf-8") as f:
                camera = json.load(f)
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise AddonError(f"{path}: not a camera JSON file ({str(exc).splitlines()[0]})") from None
    if not isinstance(camera, dict) or not isinstance(camera.get("name"), str) or "params" not in camera:
        raise AddonError(f"{source}: a camera needs a \"name\" and a \"params\" list")
    params = camera["params"]
    if not isinstance(params, (list, tuple)) or not params or not all(
            isinstance(p, (int, float)) and not isinstance(p, bool) and np.isfinite(p) for p in params):
        raise AddonError(f"{source}: camera \"params\" must be a non-empty list of finite numbers")
    return {"name": camera["name"], "params": [float(p) for p in params]}


def _check_prediction(pred: Prediction, outputs: tuple[str, ...]) -> None:
    if ("mesh" in outputs or "points" in outputs):
        from .mesh import finite_mask
        if not finite_mask(pred.points, None, pred.distance).any():
            raise AddonError(f"{pred.source or 'prediction'}: no finite 3D points to build")


def _check_step(step: Any, what: str) -> int | None:
    if step is None:
        return None
    try:
        value = int(step)
    except (TypeError, ValueError):
        raise AddonError(f"{what} must be a whole number of pixels ≥ 1, got {step!r}") from None
    if value < 1 or value != step:
        raise AddonError(f"{what} must be a whole number of pixels ≥ 1, got {step!r}")
    return value


def image_name(image: Any) -> str:
    if isinstance(image, bpy.types.Image):
        base = image.name
    else:
        base = os.path.basename(os.fspath(image))
    stem, ext = os.path.splitext(base)
    return (stem if ext and stem else base) or "UniK3D"


DEMO_NOTE = ("used the bundled DEMO model (small, trained on synthetic scenes only; its camera "
             "estimate is not reliable): for real photos choose an official UniK3D checkpoint "
             "(non-commercial licence) in the preferences or with --weights")


def demo_note(made: dict) -> str | None:
    """The warning to show when a reconstruction ran on the bundled demo model, else None."""
    rig_obj = made.get("rig")
    return DEMO_NOTE if rig_obj is not None and rig_obj.get("unik3d_demo_weights") else None


# -- building ---------------------------------------------------------------------------------------
def remove_ids(ids: list) -> None:
    """Delete datablocks made by a failed build (newest first); tolerant of already-removed ones."""
    for idb in reversed(ids):
        try:
            coll = getattr(bpy.data, _DATA_BY_TYPE.get(idb.id_type, ""), None)
            if coll is not None and idb.name in coll and coll[idb.name] == idb:
                coll.remove(idb)
        except ReferenceError:
            pass


def build_from_prediction(pred: Prediction, name: str, outputs: Iterable[str] = OUTPUTS, *,
                          scene: bpy.types.Scene | None = None, mesh_step: int | None = None,
                          points_step: int | None = None, max_stretch: float | None = None,
                          image: bpy.types.Image | None = None, fit=None,
                          progress: Progress | None = None,
                          metadata: dict | None = None, exact_rig: str = "AUTO",
                          ray_map_dir: str | os.PathLike | None = None,
                          prebuilt=None) -> dict[str, bpy.types.ID]:
    """Build the rig for `pred` into a new collection named `name` (made unique by Blender).

    Returns {"collection", "rig", and per output "camera"/"mesh"/"points"/"rays", plus "image",
    "material"/"points_material" when made}. `image` reuses an existing image datablock for the
    materials and the camera background instead of packing the prediction's pixels.
    `exact_rig`: "auto" (the exact OSL camera when no parametric one reproduces the rays, Blender
    ≥ 4.5), "always" or "never"; its ray-map EXR goes to `ray_map_dir` (default: next to the saved
    .blend, else a temporary folder) and is packed into the file. `prebuilt`: a
    `prebuild.Prebuilt` made from the same image while the network ran; this build owns it from
    here on (uses what fits, removes the rest, and all of it on failure)."""
    from . import materials, mesh, points, rig
    from .prebuild import PARTS

    outputs = check_outputs(outputs)
    exact_rig = rig.check_exact_rig(exact_rig)
    if not isinstance(pred, Prediction):
        raise AddonError(f"expected a Prediction, got {type(pred).__name__}")
    if not isinstance(name, str) or not name.strip():
        raise AddonError("the reconstruction needs a non-empty name")
    mesh_step = _check_step(mesh_step, "mesh step")
    points_step = _check_step(points_step, "point step") or points.auto_step(pred.height, pred.width)
    max_stretch = mesh.DEFAULT_MAX_STRETCH if max_stretch is None else float(max_stretch)
    if not max_stretch > 0:
        raise AddonError(f"max stretch must be positive, got {max_stretch}")
    if image is not None and not isinstance(image, bpy.types.Image):
        raise AddonError(f"image must be a bpy Image datablock, got {type(image).__name__}")
    _check_prediction(pred, outputs)
    scene = scene or bpy.context.scene
    if scene is None:
        raise AddonError("no scene to build into")
    # The numpy work (camera fit, mesh and cloud arrays) runs first, side by side in threads
    # (numpy releases the GIL), so that a failure there leaves the scene untouched and the
    # Blender side below only copies finished arrays in.
    mesh_step = mesh_step or mesh.auto_step(pred.height, pred.width)
    pre = _adopt(prebuilt, pred, mesh_step, points_step)
    created: list = list(pre.ids) if pre is not None else []
    try:
        with ThreadPoolExecutor(max_workers=3) as pool:
            fit_job = None
            if "camera" in outputs and fit is None:
                from .camera_fit import fit_camera
                fit_job = pool.submit(fit_camera, pred.rays)
            geo_job = cloud_job = None
            if "mesh" in outputs:
                geo_job = pool.submit(mesh.grid_geometry, pred, mesh_step, pre is None or pre.mesh is None)
            if "points" in outputs:
                cloud_job = pool.submit(points.cloud_arrays, pred, points_step, pre is None or pre.cloud is None)
            fit = fit_job.result() if fit_job is not None else fit
            geo = geo_job.result() if geo_job is not None else None
            cloud = cloud_job.result() if cloud_job is not None else None
    except BaseException:
        remove_ids(created)
        raise

    report = progress or (lambda stage, fraction: None)
    name = name.strip()
    try:
        report("build", 0.0)
        img = image
        if img is None and pre is not None and pre.image is not None:
            img = pre.image
        if img is None and pred.image is not None:
            img = materials.new_image(name, pred.image)
            created.append(img)
        result: dict[str, bpy.types.ID] = {}
        if img is not None:
            result["image"] = img
        coll = rig.new_collection(name, scene, created)
        result["collection"] = coll
        rig_obj = rig.new_rig_empty(f"{name} Rig", coll, created)
        result["rig"] = rig_obj
        if "camera" in outputs:
            cam = rig.build_camera(pred, f"{name} Camera", img, created, fit=fit, exact_rig=exact_rig,
                                   directory=ray_map_dir)
            rig.attach(cam, rig_obj, coll)
            result["camera"] = cam
        if "rays" in outputs:
            result["rays"] = rig.build_ray_fan(pred, f"{name} Ray Fan", rig_obj, coll, created)
        report("build", 0.2)
        # Points before the mesh: converting them updates the view layer, which would otherwise
        # also evaluate the mesh's Geometry Nodes cleanup for nothing.
        if "points" in outputs:
            mean = (0.6, 0.6, 0.6)
            if pred.image is not None:
                mean = tuple(float(v) for v in materials.srgb_to_linear(
                    pred.image[::8, ::8].reshape(-1, 3)).mean(axis=0))
            pmat = materials.attribute_material(f"{name} Points", points.COLOR_ATTRIBUTE, mean)
            created.append(pmat)
            result["points_material"] = pmat
            pts = points.build_points_object(pred, f"{name} Points", step=points_step, material=pmat,
                                             created=created, arrays=cloud,
                                             prebuilt=pre.cloud if pre is not None else None)
            rig.attach(pts, rig_obj, coll)
            result["points"] = pts
        report("build", 0.6)
        if "mesh" in outputs:
            mat = materials.image_material(f"{name} Photo", img)
            created.append(mat)
            result["material"] = mat
            mesh_obj = mesh.build_mesh_object(pred, f"{name} Mesh", step=mesh_step,
                                              max_stretch=max_stretch, material=mat, created=created,
                                              geo=geo, prebuilt=pre.mesh if pre is not None else None)
            rig.attach(mesh_obj, rig_obj, coll)
            result["mesh"] = mesh_obj
        # Provenance on the rig, for scripts and for the user.
        rig_obj["unik3d_size"] = [pred.width, pred.height]
        for key, value in (metadata or {}).items():
            if value is not None:
                rig_obj[f"unik3d_{key}"] = value
        # Scene settings last: nothing above can fail after we changed them.
        rig.set_render_size(scene, pred.width, pred.height)
        if "camera" in result and scene.camera is None:
            scene.camera = result["camera"]
        if pre is not None:
            # Prebuilt parts this build did not use (the user's own image shown, a prediction
            # with invalid pixels, ...).
            used = [img, result.get("points"), result["mesh"].data if "mesh" in result else None]
            pre.discard([p for p in PARTS if getattr(pre, p) is not None and getattr(pre, p) not in used])
        report("build", 1.0)
        return result
    except BaseException:
        remove_ids(created)
        raise


def _adopt(prebuilt, pred: Prediction, mesh_step: int, points_step: int):
    """`prebuilt` when it was made for this prediction's image and grid and is intact; else it is
    removed and None returned."""
    if prebuilt is None:
        return None
    if prebuilt.alive() and prebuilt.matches(pred.height, pred.width, mesh_step, points_step):
        return prebuilt
    prebuilt.discard()
    return None


# -- worker side -------------------------------------------------------------------------------------
def _image_pixels_u8(img: bpy.types.Image) -> np.ndarray:
    """An image datablock's pixels as H×W×3 uint8 sRGB, top row first."""
    w, h = img.size
    if w == 0 or h == 0:
        raise AddonError(f"image {img.name!r} has no pixels (missing file or unsupported format)")
    ch = img.channels
    buf = np.empty(w * h * ch, np.float32)
    img.pixels.foreach_get(buf)
    px = buf.reshape(h, w, ch)[::-1]
    rgb = px[..., :3] if ch >= 3 else np.repeat(px[..., :1], 3, axis=2)
    if img.is_float and img.colorspace_settings.name not in ("Non-Color", "sRGB"):
        # Float buffers are scene-linear: back to sRGB as a photo would be.
        from .materials import linear_to_srgb_u8
        return np.ascontiguousarray(linear_to_srgb_u8(rgb))
    return np.ascontiguousarray(np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8))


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


class ReconstructJob:
    """One reconstruction. Construct (validates everything, touches nothing), then either `run()`
    (blocking) or `start()` + `poll()` until done + `finish()`. `cancel()` at any time."""

    def __init__(self, image: str | os.PathLike | bpy.types.Image, *, weights: str | None = None,
                 camera: Any = None, resolution_level: int = 9, outputs: Iterable[str] = OUTPUTS,
                 python: str | None = None, device: str = "cpu", allow_network: bool = False,
                 mesh_step: int | None = None, points_step: int | None = None,
                 max_stretch: float | None = None, scene: bpy.types.Scene | None = None, progress: Progress | None = None,
                 worker_root: str | os.PathLike | None = None, keep_prediction: str | None = None,
                 prediction: Prediction | str | os.PathLike | None = None, exact_rig: str = "AUTO",
                 ray_map_dir: str | os.PathLike | None = None,
                 runtime_dir: str | os.PathLike | None = None) -> None:
        from .rig import check_exact_rig
        self.outputs = check_outputs(outputs)
        self.exact_rig = check_exact_rig(exact_rig)
        self.ray_map_dir = ray_map_dir
        self.resolution_level = check_resolution_level(resolution_level)
        self.mesh_step = _check_step(mesh_step, "mesh step")
        self.points_step = _check_step(points_step, "point step")
        if max_stretch is not None and not (isinstance(max_stretch, (int, float)) and max_stretch > 0):
            raise AddonError(f"max stretch must be a positive number, got {max_stretch!r}")
        self.max_stretch = max_stretch
        self.progress = progress or (lambda stage, fraction: None)
        self.scene = scene
        self.device = str(device or "cpu")
        self.allow_network = bool(allow_network)
        self.worker_root = worker_root
        self.keep_prediction = keep_prediction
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
            self.image_path = check_image_path(image)
        else:
            raise AddonError(f"image must be a file path or an image datablock, got {type(image).__name__}")
        self.name = image_name(image)
        self.weights = check_weights(weights)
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
                self.camera_dict = load_camera_json(camera)
        self.prediction: Prediction | None = None
        if prediction is not None:
            self.prediction = prediction if isinstance(prediction, Prediction) else Prediction.load(prediction)
        self.python = python or (None if self.prediction is not None else worker_client.default_python(runtime_dir))
        self.worker: worker_client.Worker | None = None
        self.tmpdir: str | None = None
        self.request: dict | None = None
        self.state = "new"          # new → loading → predicting → ready | failed | cancelled | done
        self.stage, self.fraction = "", 0.0
        self.error: str | None = None
        self.load_reply: dict | None = None
        self.predict_reply: dict | None = None
        self._pending_id: int | None = None
        self._phase = ""            # which reply is awaited: "hello", "load" or "predict"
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
            pixels = _image_pixels_u8(self.datablock)
            image_arg = os.path.join(self.tmpdir, "image.npy")
            np.save(image_arg, pixels)
            size = (pixels.shape[1], pixels.shape[0])
        rays_arg = None
        if self.camera_obj is not None:
            from .lens import camera_rays
            if size is None:
                size = tuple(self.datablock.size) if self.datablock is not None else _image_size(self.image_path)
            data = self.camera_obj.data if isinstance(self.camera_obj, bpy.types.Object) else self.camera_obj
            rays = np.asarray(camera_rays(data, int(size[0]), int(size[1])), np.float32)
            rays_arg = os.path.join(self.tmpdir, "rays.npy")
            np.save(rays_arg, rays)
        out = os.path.join(self.tmpdir, "prediction.npz")
        return {"cmd": "predict", "image": image_arg, "camera": self.camera_dict, "rays": rays_arg,
                "resolution_level": self.resolution_level, "out": out,
                "decoded": os.path.join(self.tmpdir, "decoded.npy")}

    def _set_progress(self, stage: str, fraction: float) -> None:
        self.stage, self.fraction = stage, float(fraction)
        self.progress(stage, float(fraction))

    def _on_event(self, msg: dict) -> None:
        if msg.get("event") == "progress":
            self._set_progress(str(msg.get("stage", "")), float(msg.get("fraction", 0.0)))
        elif msg.get("event") == "image" and self.request is not None:
            self._prebuild(msg.get("path"), msg.get("as_stored") is True)

    def _prebuild(self, path: Any, as_stored: bool = False) -> None:
        """The worker has decoded the image and starts its network: build what does not need the
        prediction now (see prebuild.py). Any problem here only costs the overlap: the build
        after the prediction then makes everything itself."""
        from .prebuild import prebuild
        if self.prebuilt is not None or path != self.request.get("decoded"):
            return
        t = time.perf_counter()
        try:
            pixels = np.load(path, allow_pickle=False)
            h, w = pixels.shape[:2]
            # The user's own datablock is shown when it has the decoded size (see _reusable_image).
            reuse = self.datablock is not None and tuple(self.datablock.size) == (w, h)
            # A plain photo file (the worker's `as_stored`) is packed as it is; a datablock's
            # pixels, or a file Blender would show differently (EXIF rotation, 16-bit, alpha,
            # ...), are packed from the decoded pixels.
            image_file = self.image_path if as_stored and self.datablock is None else None
            self.prebuilt = prebuild(pixels, self.name, self.outputs, mesh_step=self.mesh_step,
                                     points_step=self.points_step, pack_image=not reuse,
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
    def run(self) -> dict[str, bpy.types.ID]:
        try:
            if self.prediction is None:
                self._set_progress("worker", 0.0)
                t = time.perf_counter()
                self.worker = worker_client.get_worker(self.python, self.worker_root)
                self.request = self._prepare_request()
                self._set_progress("load", 0.0)
                self.load_reply = self.worker.ensure_loaded(self.weights, self.device, self.allow_network,
                                                            on_event=self._on_event)
                self.timings["load"] = time.perf_counter() - t
                t = time.perf_counter()
                reply = self.worker.request(self.request, on_event=self._on_event)
                self.timings["predict"] = time.perf_counter() - t
                self._accept_prediction(reply)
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
            worker = worker_client.live_worker(self.python, self.worker_root)
            if worker is None:
                self.worker = worker_client.Worker(self.python, self.worker_root)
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
        if self.worker.is_loaded(self.weights, self.device, self.allow_network):
            self.load_reply = self.worker.load_reply
            self._submit_predict()
        else:
            self._pending_id = self.worker.submit_load(self.weights, self.device, self.allow_network)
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
        for msg in self.worker.poll():
            if msg.get("dead"):
                worker_client.forget(self.worker)
                self._fail(msg.get("error") or "the UniK3D worker stopped")
                break
            if msg.get("id") != self._pending_id:
                continue
            if "event" in msg:
                self._on_event(msg)
                continue
            if self._phase == "hello":
                try:
                    self.worker.accept_hello(msg)   # kills the worker and raises on refusal
                    worker_client.adopt(self.worker)
                    self._after_hello()
                except AddonError as exc:
                    self._fail(str(exc))
                    break
                continue
            if not msg.get("ok"):
                self._fail(msg.get("error") or f"the worker failed during {self.state}")
                break
            if self._phase == "load":
                self.worker.loaded_with(msg)
                self.load_reply = msg
                try:
                    self._submit_predict()
                except AddonError as exc:
                    self._fail(str(exc))
                    break
            else:
                try:
                    self._accept_prediction(msg)
                    self.state = "ready"
                except AddonError as exc:
                    self._fail(str(exc))
                break
        return self.state

    def cancel(self) -> None:
        """Stop now: the worker is killed (the next run starts a fresh one), nothing is built."""
        if self.worker is not None and self.state in ("loading", "predicting"):
            worker_client.forget(self.worker)
        if self.state not in ("done", "failed"):
            self.state = "cancelled"
        self._cleanup()

    # -- common ------------------------------------------------------------------------------------
    def _accept_prediction(self, reply: dict) -> None:
        if not reply.get("ok"):
            raise AddonError(reply.get("error") or "the worker could not make a prediction")
        self.predict_reply = reply
        path = reply.get("out") or self.request["out"]
        self.prediction = Prediction.load(path)
        if self.keep_prediction:
            shutil.copyfile(path, self.keep_prediction)

    def finish(self) -> dict[str, bpy.types.ID]:
        """Build the objects (main thread) once the state is "ready"."""
        if self.state != "ready" or self.prediction is None:
            raise AddonError(f"reconstruction is not ready ({self.error or self.state})")
        try:
            t = time.perf_counter()
            meta = {
                "source": self.image_path or (self.datablock.name if self.datablock else None),
                "resolution_level": self.resolution_level,
                "weights": (self.load_reply or {}).get("weights"),
                "arch": (self.load_reply or {}).get("arch"),
                "demo_weights": (self.load_reply or {}).get("demo"),
                "model_seconds": (self.predict_reply or {}).get("seconds"),
            }
            result = build_from_prediction(
                self.prediction, self.name, self.outputs, scene=self.scene, mesh_step=self.mesh_step,
                points_step=self.points_step, max_stretch=self.max_stretch, image=self._reusable_image(),
                progress=self.progress, metadata=meta, exact_rig=self.exact_rig,
                ray_map_dir=self.ray_map_dir, prebuilt=self.prebuilt)
            self.prebuilt = None   # owned (used or removed) by the build, also when it failed
            self.timings["build"] = time.perf_counter() - t
            self.timings["total"] = time.perf_counter() - self._t0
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
        self._discard_prebuilt()
        if self.tmpdir:
            shutil.rmtree(self.tmpdir, ignore_errors=True)
            self.tmpdir = None


def reconstruct_image(image: str | os.PathLike | bpy.types.Image, *, weights: str | None = None,
                      camera: Any = None, resolution_level: int = 9,
                      outputs: Iterable[str] = OUTPUTS, python: str | None = None, device: str = "cpu",
                      mesh_step: int | None = None, points_step: int | None = None,
                      max_stretch: float | None = None, scene: bpy.types.Scene | None = None,
                      progress: Progress | None = None, allow_network: bool = False,
                      prediction: Prediction | str | os.PathLike | None = None,
                      keep_prediction: str | None = None, exact_rig: str = "AUTO",
                      ray_map_dir: str | os.PathLike | None = None,
                      runtime_dir: str | os.PathLike | None = None) -> dict[str, bpy.types.ID]:
    """Reconstruct one image into a new collection; returns the created datablocks by role.

    `image`: a file path or an image datablock (packed/generated ones are sent as pixels).
    `camera`: None (the model predicts the camera), a Blender camera object (its rays condition
    the model), or a `{"name", "params"}` dict / JSON path. `prediction`: skip the worker and
    build from this Prediction or .npz. `outputs` may add "rays" (the ray fan); `exact_rig`:
    "auto", "always" or "never" (see `build_from_prediction`). Without `python`, the worker runs
    in the managed runtime in `runtime_dir` (default: the add-on's user folder). Raises AddonError
    (one line) for any bad input."""
    job = ReconstructJob(image, weights=weights, camera=camera, resolution_level=resolution_level,
                         outputs=outputs, python=python, device=device, allow_network=allow_network,
                         mesh_step=mesh_step, points_step=points_step, max_stretch=max_stretch,
                         scene=scene, progress=progress, prediction=prediction,
                         keep_prediction=keep_prediction, exact_rig=exact_rig,
                         ray_map_dir=ray_map_dir, runtime_dir=runtime_dir)
    return job.run()
