"""The plain functions behind `python -m model` and the worker: check the request, predict,
write the `.npz` (and `.ply`) atomically.

Output files are written to a temporary file in the target folder and renamed at the end, so a
failed run never leaves a partial or stale-looking result behind.
"""
from __future__ import annotations

import errno
import os
import tempfile
import signal
import threading
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .errors import UniK3DError

NPZ_KEYS = ("points", "rays", "depth", "distance", "confidence", "intrinsics", "sh_coeffs",
            "image", "net_hw")
Progress = Callable[[str, float], None]


def check_output(path: str | os.PathLike, what: str = "output") -> Path:
    """An output path whose folder exists and can really be written, and which is not itself a
    folder nor something other than a plain file (a device, a pipe)."""
    if not isinstance(path, (str, os.PathLike)) or not os.fspath(path).strip():
        raise UniK3DError(f"{what}: expected a file path, got {path!r}")
    out = Path(os.path.realpath(Path(path).expanduser()))
    if out.is_dir():
        raise UniK3DError(f"{out}: {what} is a folder, expected a file path")
    if out.exists() and not out.is_file():
        raise UniK3DError(f"{out}: {what} exists and is not a plain file (a device, pipe or socket)")
    if not out.parent.is_dir():
        raise UniK3DError(f"{out}: {what} folder {out.parent} does not exist")
    _probe(out, what)
    return out


def _probe(out: Path, what: str) -> None:
    """Create and remove a file beside `out`: permissions say nothing for root, nor for
    read-only file systems, /proc or /sys, so only a real write tells."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".unik3d_probe_", dir=out.parent)
    except OSError as exc:
        why = {errno.ENOENT: "it takes no new files", errno.EROFS: "read-only file system",
               errno.EACCES: "permission denied", errno.EPERM: "not permitted",
               errno.ENOSPC: "no space left"}.get(exc.errno, exc.strerror or str(exc))
        raise UniK3DError(f"{out}: {what} cannot be written in {out.parent} ({why})") from None
    os.close(fd)
    os.remove(probe)


def _same(a: Path, b: Any) -> bool:
    if not isinstance(b, (str, os.PathLike)):
        return False
    b = Path(b).expanduser()
    if not b.exists():
        return False
    try:
        return a.resolve() == b.resolve() or (a.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def check_outputs(out: str | os.PathLike, ply: str | os.PathLike | None = None,
                  image: Any = None, inputs: Mapping[str, Any] | None = None) -> tuple[Path, Path | None]:
    """The npz (and ply) output paths, checked; neither may be an input file (the image, or
    any of `inputs`: {option: path}) nor the other one."""
    out_path = check_output(out, "output")
    ply_path = check_output(ply, "ply output") if ply is not None else None
    if ply_path is not None and (ply_path == out_path or _same(out_path, ply_path)):
        raise UniK3DError(f"{out_path}: --out and --ply name the same file")
    sources = {"the input image": image, **(inputs or {})}
    for option, path in (("--out", out_path), ("--ply", ply_path)):
        for label, source in sources.items():
            if path is not None and _same(path, source):
                raise UniK3DError(f"{path}: {option} would overwrite the input ({label})")
    return out_path, ply_path


def check_level(level: Any, whole_band: bool = True) -> int:
    """resolution_level: an integer from 0 to 9, or -1 (the official unset default: the whole
    band) where `whole_band`."""
    low = -1 if whole_band else 0
    if isinstance(level, str) and level.strip().lstrip("-").isdigit():
        level = int(level)
    if isinstance(level, bool) or not isinstance(level, int) or not low <= level <= 9:
        if whole_band:
            raise UniK3DError(f"resolution_level {level!r} is not an integer from -1 to 9")
        raise UniK3DError(f"resolution level must be an integer 0–9, got {level!r}")
    return level


def load_camera(camera: Any):
    """A `model.cameras` camera from a JSON file path, a `{"name", "params"}` dict, or None."""
    if camera is None:
        return None
    from . import cameras
    if isinstance(camera, (str, os.PathLike)):
        return cameras.load_camera_json(camera)
    return cameras.camera_from_json(camera)


def load_rays(path: str | os.PathLike | None, hw: tuple[int, int]) -> np.ndarray | None:
    """An (H, W, 3) finite float ray map from a `.npy` file, matching the image size."""
    if path is None:
        return None
    if not isinstance(path, (str, os.PathLike)):
        raise UniK3DError(f"rays: expected a .npy file path, got {type(path).__name__}")
    p = Path(path).expanduser()
    if not p.is_file():
        raise UniK3DError(f"{p}: rays file not found")
    try:
        rays = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UniK3DError(f"{p}: not a readable .npy ray map ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(rays, np.ndarray) or rays.shape != (hw[0], hw[1], 3):
        shape = list(getattr(rays, "shape", ()))
        raise UniK3DError(f"{p}: ray map shape {shape} does not match the image, expected "
                          f"[{hw[0]}, {hw[1]}, 3]")
    if not np.issubdtype(rays.dtype, np.floating) or not np.isfinite(rays).all():
        raise UniK3DError(f"{p}: ray map must hold finite float values")
    return rays


def predict_to_files(predictor, image: Any, out: str | os.PathLike, *, camera: Any = None,
                     rays: Any = None, resolution_level: int = 9, ply: str | os.PathLike | None = None,
                     progress: Progress | None = None,
                     on_image: Callable[[np.ndarray], None] | None = None) -> dict[str, np.ndarray]:
    """Run `predictor.predict` and write `out` (.npz with NPZ_KEYS) and optionally `ply`.

    `image`: a path / PIL image / array; `camera`: a JSON path, dict or camera; `rays`: a `.npy`
    path or an array. Inputs are all checked before the network runs. `on_image` gets the
    decoded image (H×W×3 uint8) just before the network starts.
    """
    from .images import load_image
    report = progress or (lambda stage, fraction: None)
    out_path, ply_path = check_outputs(out, ply, image)
    level = check_level(resolution_level)
    report("image", 0.0)
    img = load_image(image)
    cam = load_camera(camera)
    ray_map = rays if isinstance(rays, np.ndarray) else load_rays(rays, img.shape[:2])
    if on_image is not None:
        on_image(img)
    report("network", 0.0)
    pred = predictor.predict(img, camera=cam, rays=ray_map, resolution_level=level)
    report("network", 1.0)
    missing = [k for k in NPZ_KEYS if k not in pred]
    if missing:
        raise UniK3DError(f"prediction lacks {', '.join(missing)}")
    arrays = {k: np.asarray(v) for k, v in pred.items()}
    report("write", 0.0)
    write_outputs(arrays, out_path, ply_path)
    report("write", 1.0)
    return arrays


def write_outputs(arrays: Mapping[str, np.ndarray], out: Path, ply: Path | None = None) -> None:
    """Write the npz (and the ply) to temporary files, then rename all of them into place."""
    with ExitStack() as cleanup:
        tmp_npz = _temp_beside(out, cleanup)
        with open(tmp_npz, "wb") as f:
            np.savez(f, **arrays)
        moves = [(tmp_npz, out)]
        if ply is not None:
            tmp_ply = _temp_beside(ply, cleanup)
            write_ply(tmp_ply, arrays["points"], arrays["image"], arrays["confidence"])
            moves.append((tmp_ply, ply))
        done: list[Path] = []
        with _sigint_held():
            try:
                for tmp, final in moves:
                    os.replace(tmp, final)
                    done.append(final)
            except OSError as exc:
                for final in done:  # all or nothing
                    final.unlink(missing_ok=True)
                raise UniK3DError(f"{final}: cannot write ({exc.strerror or exc})") from None


@contextmanager
def _sigint_held():
    """Ctrl-C waits while the outputs are renamed into place (all of them, or none): the
    KeyboardInterrupt comes right after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if held and previous is signal.default_int_handler:
        raise KeyboardInterrupt
    if held and callable(previous):
        previous(signal.SIGINT, None)


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray,
              confidence: np.ndarray) -> int:
    """Binary little-endian PLY: x y z float32, red green blue uchar, confidence float32.

    Coordinates are the prediction's OpenCV camera frame (x right, y down, z forward, metres);
    only points with three finite coordinates are written. Returns the vertex count."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rgb = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    conf = np.asarray(confidence, dtype=np.float32).reshape(-1)
    if not (len(pts) == len(rgb) == len(conf)):
        raise UniK3DError(f"ply: points ({len(pts)}), colours ({len(rgb)}) and confidence "
                          f"({len(conf)}) differ in size")
    keep = np.isfinite(pts).all(axis=1)
    vertex = np.empty(int(keep.sum()), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                              ("red", "u1"), ("green", "u1"), ("blue", "u1"),
                                              ("confidence", "<f4")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = pts[keep, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = rgb[keep, i]
    vertex["confidence"] = conf[keep]
    header = ("ply\nformat binary_little_endian 1.0\n"
              "comment UniK3D prediction: OpenCV camera frame (x right, y down, z forward), metres\n"
              f"element vertex {len(vertex)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property float confidence\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())
    return len(vertex)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _temp_beside(final: Path, cleanup: ExitStack) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent)
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results should be like any new file
    cleanup.callback(lambda: tmp.unlink(missing_ok=True))
    return tmp
