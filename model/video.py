"""Frame-exact video decoding and per-frame prediction for the `predict_frames` worker command.

Frame N is the N-th frame of the video in presentation order, 1-based (as Blender numbers a movie
strip placed at frame 1). An image sequence is given as a list of file paths; frame N is the N-th
path. Each finished frame is written atomically to `out_dir/frame_{N:06d}.npz` (the keys of an
image prediction plus `frame`), so a killed run leaves only whole frames behind and the next run
skips them (resume).

Decoding runs in a background thread one frame ahead of inference and writing runs in another,
so both hide behind the network (PyAV and numpy release the GIL while they work).
"""
from __future__ import annotations

import glob
import json
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from .errors import UniK3DError

Source = str | os.PathLike | Sequence[str]


@dataclass(frozen=True)
class VideoInfo:
    n_frames: int
    width: int
    height: int
    fps: float
    codec: str


def _import_av():
    try:
        import av  # noqa: F401
    except ImportError:
        raise UniK3DError("PyAV is not installed for this Python (pip install av); "
                          "it is needed to read video files") from None
    return av


def _is_sequence(source: Source) -> bool:
    return not isinstance(source, (str, os.PathLike))


def _name(source: Source) -> str:
    if _is_sequence(source):
        return f"image sequence ({len(source)} files)"
    return str(source)


def _open(path: str):
    """Open a container and its first video stream with a working decoder, or raise one line."""
    av = _import_av()
    if not os.path.exists(path):
        raise UniK3DError(f"{path}: video file not found")
    if os.path.isdir(path):
        raise UniK3DError(f"{path}: is a folder, not a video file")
    try:
        container = av.open(path)
    except EOFError:
        # A container that ends right after its header: no picture at all.
        raise UniK3DError(f"{path}: zero frames (the file ends before any picture)") from None
    except Exception as exc:  # PyAV raises a zoo of FFmpeg error types
        raise UniK3DError(f"{path}: not a readable video ({_short(exc)})") from None
    if not container.streams.video:
        container.close()
        raise UniK3DError(f"{path}: has no video stream")
    stream = container.streams.video[0]
    ctx = stream.codec_context
    if ctx is None or getattr(ctx, "codec", None) is None or not ctx.name or ctx.name == "none":
        container.close()
        raise UniK3DError(f"{path}: unsupported video codec")
    return container, stream


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:160]


def probe(source: Source) -> VideoInfo:
    """Frame count and size of a video file (or image sequence), checked to be decodable."""
    if _is_sequence(source):
        paths = list(source)
        if not paths:
            raise UniK3DError("image sequence: zero frames")
        first = _load_image(paths[0])
        return VideoInfo(len(paths), first.shape[1], first.shape[0], 0.0, "image")
    path = os.fspath(source)
    container, stream = _open(path)
    try:
        # Container metadata is often missing (Matroska) or approximate, so count the packets that
        # carry a picture; decoding then confirms every requested frame exists.
        count = len(_packet_index(container, stream, path)[0])
        if count == 0:
            raise UniK3DError(f"{path}: zero frames (none decodes: the file is cut short, or not a movie)")
        width, height = int(stream.codec_context.width), int(stream.codec_context.height)
        if width <= 0 or height <= 0:
            raise UniK3DError(f"{path}: unsupported video codec {stream.codec_context.name} "
                              "(no picture size)")
        rate = stream.average_rate or stream.guessed_rate
        fps = float(rate) if rate else 0.0
        return VideoInfo(count, width, height, fps, stream.codec_context.name)
    finally:
        container.close()


def _load_image(path: str) -> np.ndarray:
    # Not images.load_image: a strip's frames must be the pixels Blender's sequencer and the
    # footage texture show, and Blender ignores EXIF orientation, so no exif_transpose here.
    from PIL import Image
    if not os.path.isfile(path):
        raise UniK3DError(f"{path}: image sequence frame not found")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except Exception as exc:
        raise UniK3DError(f"{path}: not a readable image ({_short(exc)})") from None


def iter_frames(source: Source, frames: Sequence[int], seek_after: int = 48
                ) -> Iterator[tuple[int, np.ndarray, float]]:
    """Yield (frame number, H×W×3 uint8 RGB, decode seconds) for the wanted frames, ascending.

    Decodes in presentation order; pictures that are not wanted are never converted to RGB. A
    range starting past `seek_after` seeks to the keyframe before it (a farm chunk late in a long
    clip) and numbers frames by timestamp rank, which is the same numbering (see `_seek_plan`).
    """
    wanted = sorted(set(int(n) for n in frames))
    if not wanted:
        return
    if _is_sequence(source):
        paths = list(source)
        for n in wanted:
            t0 = time.perf_counter()
            image = _load_image(paths[n - 1])
            yield n, image, time.perf_counter() - t0
        return
    path = os.fspath(source)
    if wanted[0] > seek_after:
        seeking = _seek_plan(path, wanted[0])
        if seeking is not None:
            yield from _decode(path, wanted, *seeking)
            return
    yield from _decode(path, wanted, None, None)


def _packet_index(container, stream, path: str) -> tuple[list, list]:
    """(pts of every picture packet, pts of the keyframe packets), in file order."""
    pts, keys = [], []
    try:
        for packet in container.demux(stream):
            if packet.size:
                pts.append(packet.pts)
                if packet.is_keyframe:
                    keys.append(packet.pts)
    except Exception as exc:
        raise UniK3DError(f"{path}: damaged video ({_short(exc)})") from None
    return pts, keys


def _seek_plan(path: str, first: int) -> tuple[dict, int] | None:
    """For a range that starts late in the clip: ({pts: frame number}, keyframe pts to seek to).

    Frame N is the picture with the N-th smallest timestamp (presentation order), so sorting the
    packets' timestamps numbers every frame without decoding; decoding can then start at the last
    keyframe at or before frame `first`. None (decode from the start) when timestamps are missing
    or repeat, where only counting decoded pictures is exact.
    """
    container, stream = _open(path)
    try:
        pts, keys = _packet_index(container, stream, path)
    finally:
        container.close()
    if not pts or any(p is None for p in pts) or len(set(pts)) != len(pts) or first > len(pts):
        return None
    order = sorted(pts)
    target = order[first - 1]
    before = [k for k in keys if k is not None and k <= target]
    if not before:
        return None
    return {p: i + 1 for i, p in enumerate(order)}, max(before)


def _decode(path: str, wanted: list[int], numbers: dict | None, seek_pts: int | None
            ) -> Iterator[tuple[int, np.ndarray, float]]:
    """Decode in presentation order; frame numbers by counting, or from timestamps after a seek."""
    container, stream = _open(path)
    try:
        pending = iter(wanted)
        target = next(pending)
        index = 0
        t0 = time.perf_counter()
        try:
            if seek_pts is not None:
                container.seek(seek_pts, stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                if numbers is None:
                    index += 1
                else:
                    index = numbers.get(frame.pts, -1)
                    if index < 0:
                        # A picture whose timestamp no packet had: numbering is unsafe, so start
                        # over counting from the first frame.
                        container.close()
                        yield from _decode(path, [target, *pending], None, None)
                        return
                if index < target:
                    continue
                if index > target:
                    raise UniK3DError(f"{path}: frame {target} could not be decoded")
                rgb = frame.to_ndarray(format="rgb24")
                yield target, rgb, time.perf_counter() - t0
                t0 = time.perf_counter()
                target = next(pending, None)
                if target is None:
                    return
        except UniK3DError:
            raise
        except Exception as exc:
            raise UniK3DError(f"{path}: decoding failed at frame {index + 1} ({_short(exc)})") from None
        raise UniK3DError(f"{path}: frame {target} is outside the clip (only {index} frames decode)")
    finally:
        container.close()


def _prefetch(iterator: Iterator, depth: int = 2) -> Iterator:
    """Run an iterator in a thread, `depth` items ahead; exceptions surface in the consumer."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for item in iterator:
                while not stop.is_set():
                    try:
                        q.put(("item", item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(("end", done))
        except BaseException as exc:  # re-raised in the consumer
            q.put(("error", exc))

    thread = threading.Thread(target=work, name="unik3d-decode", daemon=True)
    thread.start()
    try:
        while True:
            kind, value = q.get()
            if kind == "item":
                yield value
            elif kind == "error":
                raise value
            else:
                return
    finally:
        stop.set()
        thread.join(timeout=5)


def frame_path(out_dir: str | os.PathLike, n: int) -> Path:
    return Path(out_dir) / f"frame_{int(n):06d}.npz"


def _save_npz(path: Path, arrays: dict) -> None:
    """Write an npz so that readers only ever see a complete file (write then rename)."""
    tmp = path.with_name(f"{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _clean_stale(out_dir: Path, frames: Sequence[int]) -> None:
    """Remove what a killed run left half-written of these frames. Only these: chunks of one shot
    may be running into the same folder at this moment, each writing its own frames."""
    for n in frames:
        for stale in glob.glob(glob.escape(str(frame_path(out_dir, n))) + ".tmp*"):
            try:
                os.remove(stale)
            except OSError:
                pass


def parse_frames(frames) -> list[int]:
    if not isinstance(frames, (list, tuple)) or not frames:
        raise UniK3DError("frames: expected a non-empty list of 1-based frame numbers")
    out = []
    for n in frames:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise UniK3DError(f"frames: {n!r} is not a 1-based frame number")
        out.append(int(n))
    return sorted(set(out))


def check_range(frames: Sequence[int], info: VideoInfo, name: str) -> None:
    lo, hi = min(frames), max(frames)
    if hi > info.n_frames:
        raise UniK3DError(f"{name}: frames {lo}-{hi} are outside the clip (it has {info.n_frames} "
                          f"frames, 1-{info.n_frames})")


def sample_frames(frames: Sequence[int], count: int) -> list[int]:
    """`count` frames spread evenly over the range, ends included."""
    frames = sorted(set(int(n) for n in frames))
    count = max(1, min(int(count), len(frames)))
    if count == 1:
        return [frames[len(frames) // 2]]
    idx = np.round(np.linspace(0, len(frames) - 1, count)).astype(int)
    return sorted(set(frames[i] for i in idx))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    dot = np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(dot))


def estimate_lens(predictor, source: Source, frames: Sequence[int], resolution_level: int,
                  out_dir: Path, progress: Callable[[float], None] | None = None) -> dict:
    """Robust lens from frames sampled across the range: per-pixel median of the predicted rays.

    Returns {"rays": (H,W,3) unit, "intrinsics": (4,), "report": {...}}. The result is stored in
    `out_dir/lens.npz` and reused when the same frames were sampled at the same resolution level,
    so a resumed run (or another chunk of the same shot) conditions on exactly the same lens.
    """
    frames = list(frames)
    cache = out_dir / "lens.npz"
    if cache.exists():
        with np.load(cache) as data:
            if (list(data["sample_frames"]) == frames
                    and int(data["resolution_level"]) == int(resolution_level)):
                return {"rays": data["rays"], "intrinsics": data["intrinsics"],
                        "report": json.loads(str(data["report"]))}
    rays, intr = [], []
    for k, (_, image, _) in enumerate(iter_frames(source, frames)):
        out = predictor.predict(image, resolution_level=resolution_level)
        rays.append(np.asarray(out["rays"], np.float32))
        intr.append(np.asarray(out["intrinsics"], np.float64))
        if progress:
            progress((k + 1) / len(frames))
    stack = np.stack(rays)
    median = np.median(stack, axis=0)
    median /= np.maximum(np.linalg.norm(median, axis=-1, keepdims=True), 1e-6)
    median = median.astype(np.float32)
    intr_arr = np.stack(intr)
    intr_med = np.median(intr_arr, axis=0)
    # How far each sampled frame's own rays stray from the locked lens.
    dev = np.array([float(np.mean(_angle_deg(r, median))) for r in stack])
    report = {
        "sample_frames": frames,
        "hfov_deg": [float(np.degrees(v)) for v in intr_arr[:, 0]],
        "vfov_deg": [float(np.degrees(v)) for v in intr_arr[:, 1]],
        "hfov_deg_median": float(np.degrees(intr_med[0])),
        "hfov_deg_std": float(np.degrees(np.std(intr_arr[:, 0]))),
        "hfov_deg_range": float(np.degrees(np.ptp(intr_arr[:, 0]))),
        "cx_px_std": float(np.std(intr_arr[:, 2])),
        "cy_px_std": float(np.std(intr_arr[:, 3])),
        "ray_deviation_deg_mean": float(np.mean(dev)),
        "ray_deviation_deg_max": float(np.max(dev)),
    }
    _save_npz(cache, {"rays": median, "intrinsics": intr_med.astype(np.float32),
                      "sample_frames": np.asarray(frames, np.int64),
                      "resolution_level": np.int64(resolution_level),
                      "report": np.asarray(json.dumps(report))})
    return {"rays": median, "intrinsics": intr_med.astype(np.float32), "report": report}


class _Writer:
    """Writes frames in a thread, one at a time, and calls `done(n, write_s)` after each."""

    def __init__(self, done: Callable[[int, float], None]):
        self._q: queue.Queue = queue.Queue(maxsize=2)
        self._done = done
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="unik3d-write", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            path, arrays, n = item
            if self._error is not None:
                continue
            try:
                t0 = time.perf_counter()
                _save_npz(path, arrays)
                self._done(n, time.perf_counter() - t0)
            except BaseException as exc:
                self._error = exc

    def put(self, path: Path, arrays: dict, n: int) -> None:
        self.check()
        self._q.put((path, arrays, n))

    def check(self) -> None:
        if self._error is not None:
            exc = self._error
            if isinstance(exc, OSError):
                raise UniK3DError(f"{exc.filename or 'output'}: cannot write frame ({exc.strerror})")
            raise exc

    def close(self) -> None:
        self._q.put(None)
        self._thread.join()
        self.check()


def predict_frames(predictor, request: dict, emit: Callable[[dict], None]) -> dict:
    """Run the predictor on video frames, one npz per frame; see the module docstring.

    `request` keys: id, video (path or list of image paths), frames (1-based), camera, rays,
    resolution_level, out_dir, lock_lens, lens_samples, and optionally lens_frames (the frames to
    sample the lens from, so that chunks of one shot lock the same lens; default: `frames`) and
    keys (the outputs to store; default all).
    """
    t_start = time.perf_counter()
    rid = request.get("id")
    source = request.get("video")
    if not source:
        raise UniK3DError("predict_frames: no video given")
    if isinstance(source, (list, tuple)):
        source = [os.fspath(p) for p in source]
    frames = parse_frames(request.get("frames"))
    level = int(request.get("resolution_level", 9))
    out_dir = request.get("out_dir")
    if not out_dir:
        raise UniK3DError("predict_frames: no out_dir given")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UniK3DError(f"{out_dir}: cannot create output folder ({exc.strerror})") from None
    info = probe(source)
    name = _name(source)
    check_range(frames, info, name)
    _clean_stale(out_dir, frames)

    camera = request.get("camera")
    rays = None
    if request.get("rays"):
        rays_path = request["rays"]
        try:
            rays = np.load(rays_path).astype(np.float32)
        except Exception as exc:
            raise UniK3DError(f"{rays_path}: not a readable .npy ray map ({_short(exc)})") from None
        if rays.shape != (info.height, info.width, 3):
            raise UniK3DError(f"{rays_path}: ray map is {rays.shape}, the video is "
                              f"{info.height}x{info.width}")

    lens_report = None
    todo = [n for n in frames if not frame_path(out_dir, n).exists()]
    if request.get("lock_lens") and camera is None and rays is None:
        lens_frames = parse_frames(request.get("lens_frames") or frames)
        check_range(lens_frames, info, name)
        samples = sample_frames(lens_frames, int(request.get("lens_samples") or 5))
        lens = estimate_lens(
            predictor, source, samples, level, out_dir,
            progress=lambda f: emit({"id": rid, "event": "progress", "stage": "lens", "fraction": f}))
        rays = lens["rays"]
        lens_report = lens["report"]

    # Optional "keys": store only these outputs (the add-on needs points; a 4K frame's full
    # output is ~300 MB, written and read once per frame).
    keep = set(request["keys"]) if request.get("keys") else None
    total = len(frames)
    done_count = total - len(todo)
    lock = threading.Lock()
    times = {"decode_s": 0.0, "infer_s": 0.0, "write_s": 0.0}
    pending: dict[int, tuple[float, float]] = {}

    def written(n: int, write_s: float) -> None:
        nonlocal done_count
        with lock:
            decode_s, infer_s = pending.pop(n)
            done_count += 1
            times["write_s"] += write_s
            emit({"id": rid, "event": "frame", "frame": n, "done": done_count, "total": total,
                  "decode_s": round(decode_s, 6), "infer_s": round(infer_s, 6),
                  "write_s": round(write_s, 6)})

    writer = _Writer(written)
    try:
        for n, image, decode_s in _prefetch(iter_frames(source, todo)):
            t0 = time.perf_counter()
            out = predictor.predict(image, camera=camera, rays=rays, resolution_level=level)
            infer_s = time.perf_counter() - t0
            arrays = {k: np.asarray(v) for k, v in out.items() if keep is None or k in keep}
            arrays["frame"] = np.int64(n)
            with lock:
                pending[n] = (decode_s, infer_s)
                times["decode_s"] += decode_s
                times["infer_s"] += infer_s
            writer.put(frame_path(out_dir, n), arrays, n)
    finally:
        writer.close()
    reply = {"id": rid, "ok": True, "out_dir": str(out_dir), "frames": frames,
             "computed": len(todo), "skipped": total - len(todo),
             "video": {"frames": info.n_frames, "width": info.width, "height": info.height,
                       "fps": info.fps, "codec": info.codec},
             "seconds": round(time.perf_counter() - t_start, 6),
             **{k: round(v, 6) for k, v in times.items()}}
    if lens_report is not None:
        reply["lens"] = lens_report
    return reply
