"""A folder of per-frame predictions → the frames a shot is built from (`--from-predictions DIR`).

The folder holds `frame_NNNNNN.npz` for video frame N (1-based), as `python -m model frames`
and the add-on's worker write them, or as any other tool or a ground truth does. A file holds
either the worker's `points` (H×W×3, OpenCV camera frame, metres) or `rays` (H×W×3 unit) and
`distance` (H×W metres along the ray; NaN where there is no surface), optionally `confidence`
(H×W, larger = less reliable), `image` (H×W×3 uint8, the frame's pixels) and `frame` (N). An
optional `predictions.json` (written by `python -m model frames`) tells the settings the frames
were made with: the locked lens, the frame rate, the model.

`scan` checks every wanted file before anything is built, reading only the array headers (fast
for 4K frames): missing frames are named together, and a file with a missing key, a wrong shape,
a pickled array or another size than the first frame is named with what is wrong. `runner` then
feeds the frames to a shot as the worker would (the ShotJob runner protocol in video/shot.py),
without the network. bpy-free.
"""
from __future__ import annotations

import json
import os
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import AddonError
from .frames import format_frames

RECORD = "predictions.json"
RECORD_FORMAT = "unik3d-frame-predictions"
_NAME = re.compile(r"frame_(\d{6,})\.npz")


def frame_file(folder: Path, n: int) -> Path:
    return folder / f"frame_{int(n):06d}.npz"


def available(folder: str | os.PathLike) -> list[int]:
    """The frame numbers that have a file in `folder`, sorted."""
    return sorted(int(m.group(1)) for p in Path(folder).iterdir() if (m := _NAME.fullmatch(p.name)))


@dataclass(frozen=True)
class FrameSet:
    folder: Path
    frames: list[int]
    width: int
    height: int
    record: dict | None        # predictions.json, when there is one

    @property
    def lock_lens(self) -> bool:
        return bool((self.record or {}).get("lock_lens"))

    @property
    def fps(self) -> float:
        return float((self.record or {}).get("fps") or 0.0)

    @property
    def demo(self) -> bool:
        return bool(((self.record or {}).get("model") or {}).get("demo"))

    def lens_report(self) -> dict | None:
        """How steady the locked lens was (lens.npz, written by the job's Lens step)."""
        path = self.folder / "lens.npz"
        if not self.lock_lens or not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as data:
                return json.loads(str(data["report"]))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):
            return None

    def model_key(self) -> str:
        """What the shot's cache records as its network: these predictions."""
        model = (self.record or {}).get("model") or {}
        made = f" ({model.get('weights')}, level {self.record.get('resolution_level')})" if model else ""
        return f"predictions:{self.folder}{made}"


def _headers(path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """(shape, dtype) of every array in an .npz, read from the headers only."""
    out = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read = {(1, 0): np.lib.format.read_array_header_1_0,
                            (2, 0): np.lib.format.read_array_header_2_0}.get(version)
                    if read is None:
                        raise ValueError(f"array format {version}")
                    shape, _, dtype = read(fh)
                out[info.filename[:-4]] = (tuple(shape), np.dtype(dtype))
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise AddonError(f"{path}: not a readable prediction .npz ({str(exc).splitlines()[0][:120]})") from None
    return out


def _size_of(path: Path, heads: dict) -> tuple[int, int]:
    """(height, width) of one frame's file, or AddonError naming the key that is wrong."""
    for key, (_, dtype) in heads.items():
        if dtype.hasobject:
            raise AddonError(f"{path}: key {key!r} is a pickled (object) array, which is never read; "
                             "save plain numeric arrays")
    if "points" in heads:
        shape = heads["points"][0]
        if len(shape) != 3 or shape[2] != 3:
            raise AddonError(f"{path}: key 'points' has shape {shape}, expected H×W×3")
    elif "rays" in heads and "distance" in heads:
        shape = heads["rays"][0]
        if len(shape) != 3 or shape[2] != 3:
            raise AddonError(f"{path}: key 'rays' has shape {shape}, expected H×W×3")
        if heads["distance"][0] != shape[:2]:
            raise AddonError(f"{path}: key 'distance' has shape {heads['distance'][0]}, expected "
                             f"{shape[0]}×{shape[1]} (metres along each ray)")
    else:
        lacking = "rays" if "rays" not in heads else "distance"
        raise AddonError(f"{path}: missing the key {lacking!r} (a frame needs 'rays' H×W×3 and "
                         "'distance' H×W, or the worker's 'points' H×W×3)")
    h, w = shape[:2]
    if min(h, w) < 2:
        raise AddonError(f"{path}: frame is {w}×{h} pixels, too small for a shot")
    for key, want in (("confidence", (h, w)), ("image", (h, w, 3))):
        if key in heads and heads[key][0] != want:
            raise AddonError(f"{path}: key {key!r} has shape {heads[key][0]}, expected "
                             + "×".join(map(str, want)))
    if "image" in heads and heads["image"][1] != np.uint8:
        raise AddonError(f"{path}: key 'image' must be uint8, got {heads['image'][1]}")
    for key, (_, dtype) in heads.items():
        if key in ("points", "rays", "distance", "confidence") and dtype.kind not in "fiu":
            raise AddonError(f"{path}: key {key!r} must hold numbers, got dtype {dtype}")
    if "frame" in heads and heads["frame"][0] not in ((), (1,)):
        raise AddonError(f"{path}: key 'frame' must be one frame number")
    return h, w


def read_record(folder: Path) -> dict | None:
    path = folder / RECORD
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise AddonError(f"{path}: not a readable predictions record ({exc})") from None
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise AddonError(f"{path}: not a UniK3D predictions record")
    return record


def scan(folder: str | os.PathLike, frames: list[int]) -> FrameSet:
    """Every wanted frame's file, checked from its headers; AddonError (one line) otherwise."""
    folder = Path(folder).expanduser().absolute()
    if not folder.is_dir():
        raise AddonError(f"{folder}: predictions folder not found")
    missing = [n for n in frames if not frame_file(folder, n).is_file()]
    if missing:
        first = frame_file(folder, missing[0]).name
        raise AddonError(f"{folder}: " + (f"frame {missing[0]} is" if len(missing) == 1 else
                                          f"frames {format_frames(missing, 6)} are")
                         + f" missing ({first}{' …' if len(missing) > 1 else ''}); nothing was built")
    size = None
    for n in frames:
        path = frame_file(folder, n)
        hw = _size_of(path, _headers(path))
        if size is None:
            size, first = hw, path.name
        elif hw != size:
            raise AddonError(f"{path}: frame is {hw[1]}×{hw[0]}, {first} is {size[1]}×{size[0]} "
                             "(a shot's frames share one size)")
    return FrameSet(folder, list(frames), size[1], size[0], read_record(folder))


def load_frame(fs: FrameSet, n: int) -> dict[str, np.ndarray]:
    """The worker's arrays for frame n (`points`, and `image`, `confidence` when present)."""
    path = frame_file(fs.folder, n)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise AddonError(f"{path}: not a readable prediction .npz ({str(exc).splitlines()[0][:120]})") from None
    if "frame" in arrays and int(np.asarray(arrays["frame"]).ravel()[0]) != n:
        raise AddonError(f"{path}: holds frame {int(np.asarray(arrays['frame']).ravel()[0])}, expected {n}")
    if "points" in arrays:
        points = np.asarray(arrays["points"], np.float32)
    else:
        rays = np.asarray(arrays["rays"], np.float32)
        norm = np.linalg.norm(rays, axis=-1)
        finite = np.isfinite(norm)
        if not finite.any() or np.abs(norm[finite] - 1.0).max() > 1e-2:
            raise AddonError(f"{path}: key 'rays' must hold unit vectors")
        distance = np.asarray(arrays["distance"], np.float32)
        with np.errstate(invalid="ignore"):
            if (np.isfinite(distance) & (distance <= 0)).any():
                raise AddonError(f"{path}: key 'distance' has values ≤ 0 (use NaN for no surface)")
        points = rays * distance[..., None]   # NaN where no ray or no surface: the grid's origin
    out = {"points": points, "frame": np.int64(n)}
    for key in ("image", "confidence", "intrinsics"):
        if key in arrays:
            out[key] = arrays[key]
    return out


def _place(fs: FrameSet, n: int, dest: Path) -> None:
    """Frame n as the worker would have written it into the shot's work folder: a hard link to a
    file that already has the worker's keys (no copy of a large frame), else a converted file."""
    src = frame_file(fs.folder, n)
    tmp = dest.with_name(dest.name + f".tmp{os.getpid()}")
    try:
        with zipfile.ZipFile(src) as zf:
            names = {i.filename[:-4] for i in zf.infolist()}
        if "points" in names:
            try:
                os.link(src, tmp)
            except OSError:   # another file system, or no hard links there
                import shutil
                shutil.copyfile(src, tmp)
        else:
            with open(tmp, "wb") as fh:
                np.savez(fh, **load_frame(fs, n))
        os.replace(tmp, dest)
    except OSError as exc:
        raise AddonError(f"{dest}: cannot write the shot's frame ({exc.strerror})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def runner(fs: FrameSet, fps: float = 0.0) -> Callable[[dict, Callable[[dict], None]], dict]:
    """A shot runner (see video/shot.py) that answers a predict_frames request from the folder;
    `fps`: the video's frame rate when the folder does not record it."""
    def run(request: dict, on_event: Callable[[dict], None]) -> dict:
        out = Path(request["out_dir"])
        out.mkdir(parents=True, exist_ok=True)
        todo = [int(n) for n in request["frames"]]
        unknown = sorted(set(todo) - set(fs.frames))
        if unknown:
            raise AddonError(f"{fs.folder}: frames {format_frames(unknown, 6)} were not checked")
        for i, n in enumerate(todo):
            _place(fs, n, out / f"frame_{n:06d}.npz")
            on_event({"event": "frame", "frame": n, "done": i + 1, "total": len(todo)})
        reply = {"ok": True, "frames": todo, "computed": 0, "skipped": len(todo), "demo": fs.demo,
                 "video": {"fps": fs.fps or float(fps or 0.0)}}
        lens = fs.lens_report()
        if lens:
            reply["lens"] = lens
        return reply
    return run
