"""Load any photo the way an image viewer shows it, as an H×W×3 uint8 RGB array.

Decisions (documented because each one changes the pixels the network sees):
- EXIF orientation is applied (the image is rotated as a viewer shows it).
- Transparency (RGBA, LA, palette with a transparent colour) is composited over **white**, as a
  browser or document viewer shows a transparent picture on a page.
- 16-bit images (I;16 grey, 48/64-bit PNG) are scaled to 8 bits (v · 255 / 65535, rounded);
  grayscale is repeated to three channels; CMYK, YCbCr, LAB and palette images become RGB.
- Arrays: uint8 as is; uint16 scaled as above; bool → 0/255; other integers must lie in 0..255;
  floats must lie in 0..1 (as matplotlib and scikit-image read them) and be finite.
- `.npy` files (what the add-on sends for packed images) go through the array rules.
Refused, with one line: a missing path, a folder, an empty file, a file that is not an image, a
truncated image, a decompression bomb (> MAX_PIXELS), a zero-size image.
"""
from __future__ import annotations

import os
import struct
import warnings
from pathlib import Path

import numpy as np

from .errors import UniK3DError

MAX_PIXELS = 178_956_970  # twice Pillow's warning threshold: Pillow's own hard limit

_ALPHA_MODES = {"RGBA", "LA", "La", "RGBa", "PA"}


def load_image(src) -> np.ndarray:
    """`src`: a path (image file or .npy), a PIL image or an array → (H, W, 3) uint8, C-contiguous."""
    if isinstance(src, (str, os.PathLike)):
        return _from_path(Path(src).expanduser())
    if isinstance(src, np.ndarray):
        return from_array(src, "image array")
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow is a hard dependency
        raise UniK3DError("image: pillow is not installed") from None
    if isinstance(src, Image.Image):
        return _from_pil(src, "image")
    raise UniK3DError(f"image: expected a path, a PIL image or a numpy array, got {type(src).__name__}")


def shown_as_stored(path: str | os.PathLike) -> bool:
    """True when `load_image(path)` gives exactly the pixels any standard decoder reads from the
    file: an 8-bit RGB JPEG or PNG without EXIF rotation. The add-on then packs the file itself
    instead of re-encoding the decoded pixels (faster, and the .blend keeps the original bytes).
    Header only; False for anything unreadable."""
    try:
        from PIL import Image
        with Image.open(Path(path).expanduser()) as im:
            if im.format not in ("JPEG", "PNG") or im.mode != "RGB":
                return False
            if "transparency" in im.info:
                return False
            return im.getexif().get(0x0112, 1) == 1   # 0x0112 = Orientation
    except Exception:  # noqa: BLE001  (only a shortcut: the decoded pixels are used instead)
        return False


def save_jpeg(rgb: np.ndarray, path: str | os.PathLike, quality: int = 95) -> None:
    """Write H×W×3 uint8 pixels as a baseline JPEG (4:4:4, no EXIF: it shows as stored)."""
    from PIL import Image
    Image.fromarray(np.ascontiguousarray(rgb, np.uint8), "RGB").save(path, "JPEG", quality=quality,
                                                                     subsampling=0)


def from_array(arr: np.ndarray, name: str = "image array") -> np.ndarray:
    """Normalise an (H,W), (H,W,1), (H,W,3) or (H,W,4) array of any supported dtype."""
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 3, 4):
        hint = " (channels first? expected H×W×C)" if arr.ndim == 3 and arr.shape[0] in (1, 3, 4) else ""
        raise UniK3DError(f"{name}: shape {list(arr.shape)} is not H×W, H×W×1, H×W×3 or H×W×4{hint}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise UniK3DError(f"{name}: zero-size image {arr.shape[1]}×{arr.shape[0]}")
    if arr.shape[0] * arr.shape[1] > MAX_PIXELS:
        raise UniK3DError(f"{name}: {arr.shape[1]}×{arr.shape[0]} is more than {MAX_PIXELS:,} pixels")
    rgb = _to_float_or_u8(arr, name)
    if rgb.shape[2] == 4:
        rgb = _over_white(rgb)
    elif rgb.shape[2] == 1:
        rgb = np.repeat(rgb, 3, axis=2)
    if rgb.dtype != np.uint8:
        rgb = np.rint(np.clip(rgb, 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb = np.ascontiguousarray(rgb)
    # Arrays viewed from PIL are read-only; callers (and torch.from_numpy) expect a normal array.
    return rgb if rgb.flags.writeable else rgb.copy()


def _to_float_or_u8(arr: np.ndarray, name: str) -> np.ndarray:
    """uint8 stays uint8 (exact); everything else becomes float32 in 0..1."""
    if arr.dtype == np.uint8:
        return arr
    if arr.dtype == np.bool_:
        return arr.astype(np.uint8) * np.uint8(255)
    if arr.dtype == np.uint16:
        return arr.astype(np.float32) / 65535.0
    if np.issubdtype(arr.dtype, np.integer):
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi > 255:
            raise UniK3DError(f"{name}: {arr.dtype} values {lo}..{hi} are outside 0..255 "
                              "(pass uint8, or uint16 for 16-bit images)")
        return arr.astype(np.uint8)
    if np.issubdtype(arr.dtype, np.floating):
        if not np.isfinite(arr).all():
            raise UniK3DError(f"{name}: contains NaN or infinite values")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < -1e-6 or hi > 1.0 + 1e-6:
            raise UniK3DError(f"{name}: float values {lo:g}..{hi:g} are outside 0..1 "
                              "(pass uint8 for 0..255 images)")
        return arr.astype(np.float32)
    raise UniK3DError(f"{name}: unsupported dtype {arr.dtype}")


def _over_white(rgba: np.ndarray) -> np.ndarray:
    """Composite straight (un-premultiplied) alpha over a white background."""
    if rgba.dtype == np.uint8:
        if (rgba[:, :, 3] == 255).all():
            return rgba[:, :, :3]
        rgba = rgba.astype(np.float32) / 255.0
    rgb, alpha = rgba[:, :, :3], rgba[:, :, 3:4]
    return rgb * alpha + (1.0 - alpha)


def _from_path(path: Path) -> np.ndarray:
    if not path.exists():
        raise UniK3DError(f"{path}: no such file")
    if path.is_dir():
        raise UniK3DError(f"{path}: is a folder, not an image file")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise UniK3DError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if size == 0:
        raise UniK3DError(f"{path}: empty file")
    if path.suffix.lower() == ".npy":
        return _from_npy(path)
    from PIL import Image, UnidentifiedImageError
    try:
        with warnings.catch_warnings():
            # Our own pixel limit applies (below); Pillow's warning threshold is half of it.
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                _check_size(im.size, str(path))
                return _from_pil(im, str(path))
    except UniK3DError:
        raise
    except UnidentifiedImageError:
        raise UniK3DError(f"{path}: not an image (unknown or unsupported format)") from None
    except Image.DecompressionBombError:
        raise UniK3DError(f"{path}: image too large (more than {MAX_PIXELS:,} pixels)") from None
    except PermissionError:
        raise UniK3DError(f"{path}: permission denied") from None
    except (OSError, SyntaxError, ValueError, EOFError, struct.error) as exc:
        raise UniK3DError(f"{path}: truncated or corrupt image ({_first_line(exc)})") from None


def _from_npy(path: Path) -> np.ndarray:
    from numpy.lib import format as npy
    try:
        # Header first: a hostile shape must not make np.load allocate gigabytes.
        with open(path, "rb") as f:
            version = npy.read_magic(f)
            reader = npy.read_array_header_1_0 if version == (1, 0) else npy.read_array_header_2_0
            shape, _, dtype = reader(f)
            data_start = f.tell()
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise UniK3DError(f"{path}: not a .npy array file ({_first_line(exc)})") from None
    if dtype.hasobject:
        raise UniK3DError(f"{path}: not a plain numpy array (it holds Python objects)")
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if len(shape) >= 2 and shape[0] * shape[1] > MAX_PIXELS:
        raise UniK3DError(f"{path}: {shape[1]}×{shape[0]} is more than {MAX_PIXELS:,} pixels")
    if path.stat().st_size < data_start + count * dtype.itemsize:
        raise UniK3DError(f"{path}: truncated .npy file (shape {list(shape)} needs more data)")
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UniK3DError(f"{path}: corrupt .npy file ({_first_line(exc)})") from None
    return from_array(arr, str(path))


def _check_size(size: tuple[int, int], name: str) -> None:
    w, h = size
    if w <= 0 or h <= 0:
        raise UniK3DError(f"{name}: zero-size image {w}×{h}")
    if w * h > MAX_PIXELS:
        raise UniK3DError(f"{name}: image too large ({w}×{h} is more than {MAX_PIXELS:,} pixels)")


def _from_pil(im, name: str) -> np.ndarray:
    from PIL import ImageOps
    _check_size(im.size, name)
    im.load()  # decode now, so that truncation is reported here and not deep inside numpy
    try:
        im = ImageOps.exif_transpose(im) or im
    except Exception:  # a broken EXIF block: show the pixels as stored, like most viewers
        pass
    mode = im.mode
    if mode in ("I;16", "I;16L", "I;16B", "I;16N", "I"):
        arr = np.asarray(im)
        if mode == "I":  # 32-bit integer images come from 16-bit sources (PNG, TIFF)
            arr = np.clip(arr, 0, 65535).astype(np.uint16)
        return from_array(arr.astype(np.uint16), name)
    if mode == "F":
        return from_array(np.asarray(im, dtype=np.float32), name)
    if mode == "P" and "transparency" in im.info or mode in _ALPHA_MODES:
        return from_array(np.asarray(im.convert("RGBA")), name)
    if mode != "RGB":
        im = im.convert("RGB")
    return from_array(np.asarray(im), name)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:160] if text else type(exc).__name__
