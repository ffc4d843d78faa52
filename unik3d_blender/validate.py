"""Every check of what a caller passes in, in one place, each failure one line (AddonError).

The options (`pipeline/options.py`, `video/options.py`), the layout functions and the command
lines all use these, so the same mistake gets the same message wherever it is made, before
anything is touched. No bpy here: the command lines check before Blender is loaded.
"""
from __future__ import annotations

import errno
import json
import os
import tempfile
from typing import Any, Iterable

import numpy as np

from . import choices
from .errors import AddonError

OUTPUTS = choices.DEFAULT_OUTPUTS
# Every output a caller may ask for: "rays" is the ray-fan visual (viewport only), off by default.
ALL_OUTPUTS = choices.values(choices.OUTPUTS)
# Float images would need Blender's view transform to look as the artist sees them; the worker
# reads 8/16-bit images only, so these are refused by name instead of failing inside the worker.
FLOAT_IMAGE_EXTENSIONS = (".exr", ".hdr")

# A rig's scale factor: the model's metric scale is off by a few times at worst, and a change
# of unit is a factor of 1000 (m ⇄ mm); beyond that the geometry only overflows float32 (1e308
# gives inf) or collapses onto the camera (1e-300).
SCALE_RANGE = (1e-3, 1e3)
# Distances along a ray, in metres: a macro subject is centimetres away, and nothing a camera on
# the ground (or a plane at 10 km, whose horizon is ~360 km off) sees lies past 1000 km; beyond
# these the scene is a point or float32 vertices lose their metres.
DISTANCE_RANGE = (1e-4, 1e6)
# Focal lengths and principal points of a known camera, in pixels: a 2000 mm lens on a sensor of
# 2 µm pixels is 1e6 px; more only makes every ray the optical axis.
MAX_CAMERA_PX = 1e6
# Voxels of a fused shot, in metres: finer than a millimetre is below any prediction's accuracy
# (and multiplies memory), coarser than 100 m merges whole buildings into one point.
VOXEL_RANGE = (1e-3, 100.0)


def make_options(cls: type, options: Any, fields: dict, what: str) -> Any:
    """`options` (an instance of the options dataclass `cls`) with `fields` replaced, or `cls`'s
    defaults with `fields`; checked by `cls` itself. An unknown keyword is one line naming it."""
    import dataclasses
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise AddonError(f"unknown {what} option {unknown[0]!r} (options: {', '.join(sorted(known))})")
    if options is None:
        return cls(**fields)
    if not isinstance(options, cls):
        raise AddonError(f"options must be a {cls.__name__}, got {type(options).__name__}")
    return dataclasses.replace(options, **fields) if fields else options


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


def check_precision(precision: Any) -> str:
    """exact (fp32, the default) or fast (reduced precision where the hardware runs it natively)."""
    return choices.check(precision, choices.PRECISION, "precision")


def check_exact_rig(value: Any) -> str:
    """"auto" / "always" / "never" (any case) → AUTO, ALWAYS or NEVER (whether this Blender can
    build the rig is `camera.rig.check_supported`'s question)."""
    return choices.check(value, choices.EXACT_RIG, "exact rig")


def check_count(value: Any, what: str, minimum: int = 1, unit: str = "") -> int | None:
    """None, or a whole number ≥ `minimum` ("a whole number of <unit> ≥ minimum" otherwise)."""
    if value is None:
        return None
    words = f"a whole number{f' of {unit}' if unit else ''} ≥ {minimum}"
    try:
        count = int(value)
    except (TypeError, ValueError, OverflowError):
        raise AddonError(f"{what} must be {words}, got {value!r}") from None
    if isinstance(value, bool) or count < minimum or count != value:
        raise AddonError(f"{what} must be {words}, got {value!r}")
    return count


def check_step(step: Any, what: str) -> int | None:
    """A density option ("mesh step", "point step"): None (automatic) or a whole number ≥ 1."""
    return check_count(step, what, unit="pixels")


def check_max_stretch(value: Any) -> float | None:
    """The mesh's depth-jump threshold: None (the default) or a positive finite number."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise AddonError(f"max stretch must be a positive number, got {value!r}")
    return float(value)


def check_image_path(path: str | os.PathLike) -> str:
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if not os.path.exists(path):
        raise AddonError(f"{path}: no such file")
    if os.path.isdir(path):
        raise AddonError(f"{path}: is a directory, not an image")
    if path.lower().endswith(FLOAT_IMAGE_EXTENSIONS):
        raise AddonError(f"{path}: float EXR/HDR images are not supported; save it as PNG, JPEG or "
                         "TIFF as it should look, or open it in Blender and choose the image datablock")
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise AddonError(f"{path}: cannot read ({exc.strerror})") from None
    if size == 0:
        raise AddonError(f"{path}: empty file, not an image")
    if not os.access(path, os.R_OK):
        raise AddonError(f"{path}: not readable")
    return path


# How a .blend starts: plain, gzip-compressed (before Blender 3.0) or zstd-compressed.
BLEND_MAGIC = (b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")


def check_blend_file(path: str | os.PathLike, what: str) -> str:
    """An existing .blend's absolute path (by its first bytes, whatever its name says)."""
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if not os.path.isfile(path):
        raise AddonError(f"{what} {path}: .blend file not found")
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        raise AddonError(f"{what} {path}: cannot read ({exc.strerror})") from None
    if not head.startswith(BLEND_MAGIC):
        raise AddonError(f"{what} {path}: not a .blend file")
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
    # fx, fy, cx, cy first for every model but Spherical (its first four are unused); OPENCV and
    # Fisheye624 may give one focal length for both (15 params).
    name = camera["name"].lower()
    if name != "spherical" and len(params) >= 4:
        focal = 1 if name in ("opencv", "fisheye624") and len(params) == 15 else 2
        if not all(0 < p <= MAX_CAMERA_PX for p in params[:focal]) or \
                max(abs(p) for p in params[focal:focal + 2]) > MAX_CAMERA_PX:
            raise AddonError(f"{source}: camera focal lengths must be in (0, {MAX_CAMERA_PX:g}] pixels and "
                             f"the principal point within ±{MAX_CAMERA_PX:g}, got {params[:focal + 2]}")
    return {"name": camera["name"], "params": [float(p) for p in params]}



def check_align(value: Any) -> str:
    """"auto" | "floor" | "level" (any case): how the rig is placed (layout/)."""
    return choices.check(value, choices.ALIGN, "align")


def check_stabilise(value: Any) -> str:
    """"off" | "scale" | "scale+lens": a shot's smoothing (video/stabilise.py)."""
    return choices.check(value, choices.STABILISE, "stabilise")


def _bounded(value: Any, bounds: tuple[float, float], not_positive: str, outside: str) -> float | None:
    """None, or `value` as a float when it is a finite number within `bounds`; the messages
    take {value} (as given) and {low} / {high}."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise AddonError(not_positive.format(value=repr(value)))
    low, high = bounds
    if not low <= value <= high:
        raise AddonError(outside.format(value=f"{value:g}", low=f"{low:g}", high=f"{high:g}"))
    return float(value)


def check_scale(value: Any, what: str = "scale", bounds: tuple[float, float] = SCALE_RANGE) -> float | None:
    """None, or a finite number within `bounds` (a factor, or with other bounds a distance in
    metres)."""
    return _bounded(value, bounds, f"{what} must be a positive number, got {{value}}",
                    f"{what} must be between {{low}} and {{high}}, got {{value}}")


def check_voxel(value: Any, what: str = "voxel size") -> float | None:
    """None, or a voxel edge in metres within VOXEL_RANGE."""
    return _bounded(value, VOXEL_RANGE, f"{what} {{value}} must be more than 0 m",
                    f"{what} {{value}} m must be between {{low}} and {{high}} m")


def check_step_fits(step: int | None, height: int, width: int, what: str) -> None:
    """A user's density step against the image it samples: the grid always keeps the border
    rows and columns, so a step past half the shorter side only adds corners (`--mesh-step
    100000` gives 4 points); at most (short side − 1) // 2 keeps a row inside."""
    if step is None or step == 1:
        return
    limit = max(1, (min(height, width) - 1) // 2)
    if step > limit:
        raise AddonError(f"{what} {step} is too large for a {width}×{height} image: at most {limit} "
                         "(a row of samples inside the border)")


def check_distances(distance: np.ndarray, source: str) -> None:
    """Finite distances (NaN: no surface) within DISTANCE_RANGE, else one line saying how many
    are out and their extremes."""
    low, high = DISTANCE_RANGE
    d = np.asarray(distance)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(d)
        out = finite & ((d < low) | (d > high))
    count = int(out.sum())
    if count:
        lo, hi = float(np.min(d, where=finite, initial=np.inf)), float(np.max(d, where=finite, initial=0.0))
        raise AddonError(f"{source}: {count} distances lie outside {low:g}–{high:g} m (from {lo:.3g} to "
                         f"{hi:.3g} m); use NaN where there is no surface")


def check_up_axis(value: Any) -> str:
    """"Z" | "Y" (any case): the up axis of the files handed to other packages."""
    return choices.check(value, choices.UP_AXIS, "up axis")


def check_output_file(path: str | os.PathLike, what: str, suffixes: Iterable[str] = ()) -> str:
    """An output file's absolute path (a link followed to the file it names, which is what gets
    replaced), refused in one line when it cannot be one: a wrong ending (when `suffixes` are
    given), a folder, something that is not a plain file (a device, a pipe: renaming over it
    would replace it), a file that cannot be overwritten, a folder that is missing or cannot
    really be written (`probe_folder`)."""
    suffixes = tuple(suffixes)
    path = os.path.realpath(os.path.abspath(os.path.expanduser(os.fspath(path))))
    if suffixes and not path.lower().endswith(suffixes):
        raise AddonError(f"{path}: the {what} must end in {' or '.join(suffixes)}")
    if os.path.isdir(path):
        raise AddonError(f"{path}: the {what} is a directory")
    if os.path.exists(path) and not os.path.isfile(path):
        raise AddonError(f"{path}: the {what} exists and is not a plain file (a device, pipe or socket)")
    folder = os.path.dirname(path)
    if not os.path.isdir(folder):
        raise AddonError(f"{path}: folder {folder} for the {what} does not exist")
    probe_folder(folder, f"{path}: the {what}")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise AddonError(f"{path}: the {what} cannot be overwritten (permission denied)")
    return path


def check_output_folder(path: str | os.PathLike, what: str) -> str:
    """An existing output folder that can really be written: its absolute path."""
    folder = os.path.realpath(os.path.abspath(os.path.expanduser(os.fspath(path))))
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise AddonError(f"{folder}: the {what} folder is a file, not a folder")
    if not os.path.isdir(folder):
        raise AddonError(f"{folder}: the {what} folder does not exist")
    probe_folder(folder, f"{folder}: the {what} folder")
    return folder


def probe_folder(folder: str, subject: str) -> None:
    """Create and remove a file in `folder`, so that a folder nothing can be written to is
    refused before any work: permissions say nothing for root, nor for read-only file systems,
    `/proc` or `/sys`. `subject` opens the message ("<path>: the PLY")."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".unik3d_probe_", dir=folder)
    except OSError as exc:
        why = {errno.ENOENT: "it takes no new files", errno.EROFS: "read-only file system",
               errno.EACCES: "permission denied", errno.EPERM: "not permitted",
               errno.ENOSPC: "no space left"}.get(exc.errno, exc.strerror or str(exc))
        raise AddonError(f"{subject} cannot be written in {folder} ({why})") from None
    os.close(fd)
    os.remove(probe)
