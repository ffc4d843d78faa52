"""The JSON-lines worker the Blender add-on talks to (`python -u -m model.worker`).

One request per stdin line, one reply (plus progress events) per stdout line; see the protocol
table in docs/ARCHITECTURE.md. stderr is free-form log. Only the standard library is imported
at start-up, so an interpreter without torch can still answer `hello` (with ok: false).

The loaded predictor is kept across requests and only reloaded when the weights or the device
change. A failing request gets `{"id", "ok": false, "error": <one line>}` and the worker stays up.
"""
from __future__ import annotations

import json
import os
import platform
import re
import sys
import time
import traceback
from typing import Any, Callable, TextIO

# Above this size a lossless copy of a decoded photo (a rotated phone picture, a 16-bit TIFF)
# would weigh more in the .blend than the geometry; the add-on then packs a quality-95 JPEG of
# the decoded pixels, which the worker writes with Pillow ("display" in the image event).
DISPLAY_JPEG_PIXELS = 2_000_000


class RequestError(Exception):
    """A malformed request (wrong field type, unknown command)."""


class Worker:
    def __init__(self, send: Callable[[dict], None]):
        self.send = send
        self.predictor = None
        self.key: tuple | None = None
        self.current_id: Any = None
        # The last prediction asked to be held (predict with "hold"), for `sample` requests.
        self.held: dict | None = None

    # -- dispatch --------------------------------------------------------------------------
    def handle(self, line: str) -> bool:
        """Handle one request line; return False when the worker should exit."""
        try:
            req = json.loads(line)
        except ValueError as exc:
            self.send({"id": None, "ok": False, "error": f"bad request: not JSON ({exc.msg})"})
            return True
        if not isinstance(req, dict):
            self.send({"id": None, "ok": False, "error": "bad request: expected a JSON object"})
            return True
        rid = req.get("id")
        cmd = req.get("cmd")
        if cmd == "quit":
            return False
        handler = {"hello": self.hello, "load": self.load, "predict": self.predict,
                   "sample": self.sample, "predict_frames": self.predict_frames,
                   "download": self.download}.get(cmd)
        self.current_id = rid
        try:
            if handler is None:
                raise RequestError(f"unknown cmd {cmd!r} (expected hello, load, predict, sample, "
                                   "predict_frames, download or quit)")
            reply = handler(req)
        except Exception as exc:  # every failure is a reply; the worker itself stays up
            reply = {"ok": False, "error": _describe(exc)}
        except KeyboardInterrupt:
            reply = {"ok": False, "error": "interrupted"}
        finally:
            self.current_id = None
        self.send({"id": rid, **reply})
        return True

    def progress(self, stage: str, fraction: float | None = None, *_: Any, **__: Any) -> None:
        event = {"id": self.current_id, "event": "progress", "stage": str(stage)}
        if fraction is not None:
            event["fraction"] = round(float(fraction), 4)
        self.send(event)

    # -- commands --------------------------------------------------------------------------
    def hello(self, req: dict) -> dict:
        info = {"python": platform.python_version(), "executable": sys.executable}
        for module in ("torch", "numpy"):
            try:
                __import__(module)
            except ImportError:
                return {"ok": False, "error": f"{module} is not installed for {sys.executable}", **info}
            except Exception as exc:  # e.g. a torch build whose native libraries fail to load
                return {"ok": False, "error": f"{module} cannot be imported by {sys.executable} "
                                              f"({_describe(exc)})", **info}
        import torch
        return {"ok": True, **info, "torch": torch.__version__.split("+")[0], "devices": devices()}

    def load(self, req: dict) -> dict:
        weights = req.get("weights")
        device = req.get("device") or "cpu"
        if weights is not None and not isinstance(weights, str):
            raise RequestError("load: \"weights\" must be a path, a hub id or null")
        if not isinstance(device, str):
            raise RequestError("load: \"device\" must be a string such as \"cpu\" or \"cuda\"")
        precision = req.get("precision") or "exact"
        if precision not in ("exact", "fast"):
            raise RequestError("load: \"precision\" must be \"exact\" or \"fast\"")
        key = (weights, device, precision)
        self.held = None
        if self.predictor is None or self.key != key:
            # Drop the old model first: holding two would double the memory for a moment.
            self.predictor, self.key = None, None
            import gc
            gc.collect()
            predictor = _import("predictor")
            self.predictor = predictor.load(weights, device=device,
                                            allow_network=bool(req.get("allow_network", False)),
                                            progress=self.progress, precision=precision)
            self.key = key
        pred = self.predictor
        plan = pred.precision_plan
        return {"ok": True, "arch": pred.arch.name, "weights": str(pred.source),
                "demo": bool(getattr(pred, "demo", False)), "device": str(pred.device),
                "precision": plan.effective, **({"note": plan.note} if plan.note else {})}

    def predict(self, req: dict) -> dict:
        if self.predictor is None:
            raise RequestError("predict: no model loaded (send a load request first)")
        image, out, hold = req.get("image"), req.get("out"), req.get("hold", False)
        if not isinstance(image, str) or not image:
            raise RequestError("predict: \"image\" must be an image or .npy file path")
        if not isinstance(hold, bool):
            raise RequestError("predict: \"hold\" must be true or false")
        if not (isinstance(out, str) and out) and not (hold and out is None):
            raise RequestError("predict: \"out\" must be an .npz file path (or null with \"hold\")")
        camera, rays = req.get("camera"), req.get("rays")
        if camera is not None and not isinstance(camera, dict):
            raise RequestError("predict: \"camera\" must be {\"name\", \"params\"} or null")
        if rays is not None and not isinstance(rays, str):
            raise RequestError("predict: \"rays\" must be a .npy file path or null")
        decoded, display = req.get("decoded"), req.get("display")
        if decoded is not None and not isinstance(decoded, str):
            raise RequestError("predict: \"decoded\" must be a .npy file path or null")
        if display is not None and not isinstance(display, str):
            raise RequestError("predict: \"display\" must be a .jpg file path or null")
        level = req.get("resolution_level", 9)
        runner = _import("runner")
        self.held = None   # a new prediction replaces the held one (and its memory) first
        start = time.perf_counter()
        on_image = None
        if decoded:
            def on_image(img) -> None:
                # The decoded pixels, for the add-on to build with while the network runs. Only
                # a head start: when they cannot be written, the add-on just goes without.
                import numpy as np
                try:
                    np.save(decoded, img, allow_pickle=False)
                except OSError:
                    return
                as_stored = _import("images").shown_as_stored(image)
                event = {"id": self.current_id, "event": "image", "path": decoded,
                         "size": [int(img.shape[1]), int(img.shape[0])], "as_stored": as_stored}
                if display and not as_stored and img.shape[0] * img.shape[1] > DISPLAY_JPEG_PIXELS:
                    try:
                        _import("images").save_jpeg(img, display)
                        event["display"] = display
                    except OSError:
                        pass
                self.send(event)
        arrays = runner.predict_to_files(self.predictor, image, out, camera=camera, rays=rays,
                                         resolution_level=level, ply=req.get("ply"),
                                         progress=self.progress, on_image=on_image)
        reply = {"ok": True, "out": out, "seconds": round(time.perf_counter() - start, 3)}
        if hold:
            self.held = arrays
            h, w = arrays["points"].shape[:2]
            reply.update(held=True, size=[int(w), int(h)], valid=runner.every_pixel_valid(arrays))
        return reply

    def sample(self, req: dict) -> dict:
        """The held prediction's values at the pixels the add-on builds from (runner.sample_arrays),
        written to `out`; the prediction is let go unless "release" is false."""
        if self.held is None:
            raise RequestError("sample: no prediction held (send a predict request with \"hold\" first)")
        out, release = req.get("out"), req.get("release", True)
        if not isinstance(out, str) or not out:
            raise RequestError("sample: \"out\" must be an .npz file path")
        if not isinstance(release, bool):
            raise RequestError("sample: \"release\" must be true or false")
        runner = _import("runner")
        start = time.perf_counter()
        self.progress("write", 0.0)
        items = runner.sample_items(self.held, req.get("grids", []), req.get("full", []),
                                    median=req.get("median") is True)
        written = runner.write_outputs(items, runner.check_output(out, "sample output"))
        self.progress("write", 1.0)
        if release:
            self.held = None
        return {"ok": True, "out": out, "bytes": int(written), "seconds": round(time.perf_counter() - start, 3)}

    def predict_frames(self, req: dict) -> dict:
        """Video frames → one npz per frame (model/video.py), with a "frame" event after each."""
        if self.predictor is None:
            raise RequestError("predict_frames: no model loaded (send a load request first)")
        self.held = None
        video = _import("video")
        reply = video.predict_frames(self.predictor, req, self.send)
        reply.pop("id", None)
        return reply


    def download(self, req: dict) -> dict:
        """Official weights from the Hub (model/hub_download.py): no torch needed, so a runtime
        can fetch weights while torch is still being checked. Cancel = kill the worker; the
        partial download resumes next time."""
        repo, dest, files = req.get("repo"), req.get("dest"), req.get("files")
        if not isinstance(repo, str) or not re.fullmatch(r"[\w.-]+/[\w.-]+", repo):
            raise RequestError("download: \"repo\" must be a hub id such as lpiccinelli/unik3d-vits")
        if not isinstance(dest, str) or not dest:
            raise RequestError("download: \"dest\" must be a folder path")
        if not (isinstance(files, list) and files and all(isinstance(f, str) and f for f in files)):
            raise RequestError("download: \"files\" must be a list of file names")
        from . import hub_download
        last = [-1.0]

        def progress(fraction: float, name: str) -> None:
            if fraction - last[0] < 0.005 and fraction < 1.0:   # a line per half percent at most
                return
            last[0] = fraction
            self.send({"id": self.current_id, "event": "progress", "stage": "download",
                       "fraction": round(float(fraction), 4), "file": name})
        result = hub_download.download(repo, dest, files, revision=req.get("revision"), progress=progress)
        return {"ok": True, **result}


def _import(name: str):
    """model.<name>, or a one-line error naming the interpreter when a dependency is missing."""
    import importlib
    try:
        importlib.import_module("torch")  # first, so that the usual culprit is the one named
        return importlib.import_module(f"{__package__ or 'model'}.{name}")
    except ImportError as exc:
        missing = exc.name or str(exc)
        raise RequestError(f"{missing} is not installed for {sys.executable}") from None


def devices() -> list[str]:
    import torch
    found = ["cpu"]
    if torch.cuda.is_available():
        found += ["cuda"] + [f"cuda:{i}" for i in range(1, torch.cuda.device_count())]
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        found.append("mps")
    return found


def _describe(exc: BaseException) -> str:
    """One line for a reply. Our own errors are already user-facing; anything else is logged."""
    from .errors import UniK3DError
    text = " ".join(str(exc).split())[:500]
    if isinstance(exc, (UniK3DError, RequestError)):
        return text or type(exc).__name__
    if isinstance(exc, MemoryError):
        return "out of memory (try a lower resolution level)"
    traceback.print_exception(exc, file=sys.stderr)
    return f"unexpected {type(exc).__name__}: {text}" if text else f"unexpected {type(exc).__name__}"


def _protocol_stream() -> TextIO:
    """Keep the real stdout for replies and point fd 1 (and sys.stdout) at stderr, so that a
    stray print() or a native library's output can never corrupt the JSON stream."""
    proto = os.fdopen(os.dup(sys.stdout.fileno()), "w", encoding="utf-8", buffering=1)
    sys.stdout.flush()
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    sys.stdout = sys.stderr
    return proto


def main() -> int:
    from .threads import passive_openmp_waits
    passive_openmp_waits()   # before torch loads
    proto = _protocol_stream()

    def send(obj: dict) -> None:
        proto.write(json.dumps(obj, separators=(", ", ": ")) + "\n")
        proto.flush()

    worker = Worker(send)
    stdin = sys.stdin.buffer
    try:
        for raw in stdin:
            line = raw.decode("utf-8", errors="replace").strip()
            if line and not worker.handle(line):
                break
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:  # the add-on went away
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
