"""The plain functions behind `python -m model` and the worker: check the request, predict,
write the `.npz` (and `.ply`) atomically, and the samples of a prediction the add-on builds from
(`sample_arrays`: the values at the pixels it reads, instead of every full-size array).

Output files are written to a temporary file in the target folder and renamed at the end, so a
failed run never leaves a partial or stale-looking result behind.
"""
from __future__ import annotations

import errno
import os
import tempfile
import signal
import threading
import zipfile
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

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
    probe_folder(out.parent, f"{out}: {what}")
    return out


def probe_folder(folder: Path, subject: str) -> None:
    """Create and remove a file in `folder`: permissions say nothing for root, nor for
    read-only file systems, /proc or /sys, so only a real write tells. `subject` opens the
    message ("<path>: the output"). The add-on's `validate.probe_folder` does the same; neither
    package imports the other (model/ runs without the add-on on farm nodes, the add-on never
    loads torch), so each keeps its own."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".unik3d_probe_", dir=folder)
    except OSError as exc:
        why = {errno.ENOENT: "it takes no new files", errno.EROFS: "read-only file system",
               errno.EACCES: "permission denied", errno.EPERM: "not permitted",
               errno.ENOSPC: "no space left"}.get(exc.errno, exc.strerror or str(exc))
        raise UniK3DError(f"{subject} cannot be written in {folder} ({why})") from None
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


def predict_to_files(predictor, image: Any, out: str | os.PathLike | None, *, camera: Any = None,
                     rays: Any = None, resolution_level: int = 9, ply: str | os.PathLike | None = None,
                     progress: Progress | None = None,
                     on_image: Callable[[np.ndarray], None] | None = None) -> dict[str, np.ndarray]:
    """Run `predictor.predict` and write `out` (.npz with NPZ_KEYS; None: no file, the caller
    keeps the returned arrays) and optionally `ply`.

    `image`: a path / PIL image / array; `camera`: a JSON path, dict or camera; `rays`: a `.npy`
    path or an array. Inputs are all checked before the network runs. `on_image` gets the
    decoded image (H×W×3 uint8) just before the network starts.
    """
    from .images import load_image
    report = progress or (lambda stage, fraction: None)
    if out is None:
        out_path, ply_path = None, (check_output(ply, "ply output") if ply is not None else None)
    else:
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
    if out_path is not None or ply_path is not None:
        report("write", 0.0)
        write_outputs(arrays, out_path, ply_path)
        report("write", 1.0)
    return arrays


def write_outputs(arrays: Mapping[str, np.ndarray] | Iterable[tuple[str, np.ndarray]], out: Path | None,
                  ply: Path | None = None) -> int:
    """Write the npz (and the ply, which needs a mapping) to temporary files, then rename all
    of them into place. Returns the npz's bytes of array data."""
    written = 0
    with ExitStack() as cleanup:
        moves = []
        if out is not None:
            tmp_npz = _temp_beside(out, cleanup)
            written = save_npz(tmp_npz, arrays)
            moves.append((tmp_npz, out))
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
    return written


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


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray] | Iterable[tuple[str, np.ndarray]]) -> int:
    """What `np.savez` writes (uncompressed members NAME.npy, any numpy reads it), in about half
    its time: each array goes to the file straight from its memory, where `np.savez` copies it
    chunk by chunk first (a 12 MP prediction is ~430 MB). `arrays`: a mapping or (name, array)
    pairs, written as they come. Returns the bytes of array data written."""
    written = 0
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for key, value in (arrays.items() if isinstance(arrays, Mapping) else arrays):
            arr = np.asarray(value)
            if not arr.flags.c_contiguous:
                arr = arr.copy(order="C")
            if arr.dtype.hasobject:
                raise UniK3DError(f"{key}: cannot save Python objects")
            with zf.open(f"{key}.npy", "w", force_zip64=True) as member:
                # A version 1.0 header holds any shape of a few dimensions.
                np.lib.format.write_array_header_1_0(member, np.lib.format.header_data_from_array_1_0(arr))
                member.write(memoryview(arr.reshape(-1)).cast("B"))
            written += arr.nbytes
    return written


# Per-pixel (H, W, …) arrays of a prediction, and what travels with any sample of it.
PIXEL_KEYS = ("points", "rays", "distance", "depth", "confidence")
SAMPLE_EXTRAS = ("net_rays", "paddings", "intrinsics", "sh_coeffs", "net_hw")


def every_pixel_valid(arrays: Mapping[str, np.ndarray]) -> bool:
    """Whether every pixel has a finite point, a finite, non-zero ray (|r|² > 1e-24, as the
    add-on's camera fit counts rays) and a finite distance > 0: then the add-on needs no
    full-size validity mask and builds from samples alone. A sum is finite only when every term
    is, so each check is one pass."""
    # float32 sums: one that overflows only makes a valid prediction travel whole (still exact).
    with np.errstate(all="ignore"):
        if not np.isfinite(np.sum(arrays["points"])):
            return False
        d = arrays["distance"]
        if not (np.isfinite(np.sum(d)) and d.min() > 0):
            return False
        rays = arrays["rays"]
        band = max(1, (1 << 20) // max(1, rays.shape[1]))
        for r in range(0, rays.shape[0], band):
            sq = np.einsum("...i,...i->...", rays[r:r + band], rays[r:r + band])
            if not (np.isfinite(sq.max()) and sq.min() > 1e-24):
                return False
    return True


def distance_stats(distance: np.ndarray, median: bool = False) -> np.ndarray:
    """(nearest, farthest, median) of the finite, positive distances, float32, NaN where there
    are none (the median also when not asked for): what the add-on's camera clipping and ray
    fan read of the full-size distances, computed as it computes them."""
    d = np.asarray(distance)
    out = np.full(3, np.nan, np.float32)
    with np.errstate(invalid="ignore"):
        lo, hi = d.min(), d.max()
        if lo > 0 and hi < np.inf:   # every distance counts (NaN fails both): no masks needed
            out[:2] = lo, hi
            if median:
                out[2] = np.median(d)
            return out
        ok = (d > 0) & (d < np.inf)
        if ok.any():
            out[0] = np.min(d, where=ok, initial=np.inf)
            out[1] = np.max(d, where=ok, initial=0.0)
            if median:
                out[2] = np.median(d[np.isfinite(d) & (d > 0)])
    return out


def check_grids(grids: Any, height: int, width: int) -> list[tuple[np.ndarray, np.ndarray, tuple[str, ...]]]:
    """A sample request's grids — [{"rows": [...], "cols": [...], "keys": [...]}, ...] — as
    (rows, cols, keys), every index inside the height × width picture."""
    if not isinstance(grids, list):
        raise UniK3DError("sample: \"grids\" must be a list of {rows, cols, keys}")
    out = []
    for k, grid in enumerate(grids):
        if not isinstance(grid, dict):
            raise UniK3DError(f"sample: grid {k} must be an object with rows, cols and keys")
        idx = []
        for name, n in (("rows", height), ("cols", width)):
            values = grid.get(name)
            if not (isinstance(values, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in values)):
                raise UniK3DError(f"sample: grid {k} {name} must be a list of whole numbers")
            arr = np.asarray(values, np.int64).reshape(-1)
            if arr.size and (arr.min() < 0 or arr.max() >= n):
                raise UniK3DError(f"sample: grid {k} {name} must lie in 0..{n - 1}")
            idx.append(arr)
        keys = grid.get("keys")
        if not (isinstance(keys, list) and keys and all(key in PIXEL_KEYS for key in keys)):
            raise UniK3DError(f"sample: grid {k} keys must be a list of {', '.join(PIXEL_KEYS)}")
        out.append((idx[0], idx[1], tuple(keys)))
    return out


def sample_arrays(arrays: Mapping[str, np.ndarray], grids: Any, full: Any = (),
                  median: bool = False) -> dict[str, np.ndarray]:
    """The arrays of a `sample` reply (docs/ARCHITECTURE.md, "Worker protocol"): `size` (H, W),
    the network map and intrinsics, per grid k `grid{k}_rows`, `grid{k}_cols` and
    `grid{k}_{key}` (the prediction's own values at those pixels), the `full` keys as they are
    (per-pixel keys or `image`) and `distance_stats` (see `distance_stats`)."""
    return dict(sample_items(arrays, grids, full, median))


def sample_items(arrays: Mapping[str, np.ndarray], grids: Any, full: Any = (),
                 median: bool = False) -> Iterator[tuple[str, np.ndarray]]:
    """`sample_arrays` one array at a time, every request field checked before the first: the
    worker writes each as it is made, so that memory freed by one is reused by the next (fresh
    memory costs more than the gather itself here)."""
    h, w = arrays["points"].shape[:2]
    if not (isinstance(full, (list, tuple)) and all(key in PIXEL_KEYS + ("image",) for key in full)):
        raise UniK3DError(f"sample: \"full\" must be a list of {', '.join(PIXEL_KEYS)} or image")
    checked = check_grids(grids, h, w)

    def items() -> Iterator[tuple[str, np.ndarray]]:
        yield from ((key, np.asarray(arrays[key])) for key in SAMPLE_EXTRAS if key in arrays)
        yield "size", np.array([h, w], np.int64)
        for k, (rows, cols, keys) in enumerate(checked):
            yield f"grid{k}_rows", rows
            yield f"grid{k}_cols", cols
            for key in keys:
                yield f"grid{k}_{key}", arrays[key][rows[:, None], cols[None, :]]
        yield from ((key, arrays[key]) for key in full)
        yield "distance_stats", distance_stats(arrays["distance"], median=bool(median))

    return items()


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
