"""Reading a prediction file made by anyone: the worker, `python -m model`, another tool, or the
ground truth of a synthetic sample.

Required keys: `rays` (H,W,3, unit, OpenCV frame: x right, y down, z forward) and `distance`
(H,W, metres along the ray). Optional: `confidence` (H,W, larger = less reliable) and `image`
(H,W,3 uint8), `intrinsics`, `sh_coeffs` as the worker writes them. Points and depth are made
from rays and distance, so a file holding only those two builds the same rig. Every problem is
one line naming the key. NaN marks pixels without a ray or a surface (sky, outside a fisheye's
image circle), as in the synthetic ground truth.
"""
from __future__ import annotations

import os
import zipfile

import numpy as np

from .. import validate
from ..errors import AddonError
from ..prediction import Prediction

REQUIRED = ("rays", "distance")


def _array(arrays: dict, key: str, path: str, shape: tuple, what: str) -> np.ndarray:
    value = arrays[key]
    if value.dtype.kind not in "fiu":
        raise AddonError(f"{path}: key {key!r} must hold numbers, got dtype {value.dtype}")
    if value.shape != shape:
        expected = "×".join(str(s) for s in shape)
        raise AddonError(f"{path}: key {key!r} has shape {value.shape}, expected {expected} ({what})")
    return value


# The largest prediction taken, in pixels: the largest single photos are 150 MP; a file that
# declares more (a 600-byte .npz can claim 100000×100000) is refused before it is read.
MAX_PIXELS = 200_000_000


def _declared_shapes(path: str) -> dict[str, tuple[int, ...]]:
    """The shape each array of an .npz says it has, read from the headers alone."""
    shapes: dict[str, tuple[int, ...]] = {}
    with zipfile.ZipFile(path) as archive:
        for info in archive.infolist():
            if not info.filename.endswith(".npy"):
                continue
            with archive.open(info) as member:
                major, _ = np.lib.format.read_magic(member)
                read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                shapes[info.filename[:-4]] = tuple(int(n) for n in read(member)[0])
    return shapes


def load_prediction_file(path: str | os.PathLike) -> Prediction:
    """The `Prediction` in an .npz with at least `rays` and `distance`; AddonError (one line
    naming the key) for a missing file, a missing key, a wrong shape or non-unit rays."""
    path = os.path.abspath(os.path.expanduser(os.fspath(path)))
    if not os.path.isfile(path):
        raise AddonError(f"{path}: prediction file not found")
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            npy = f.read(6) == b"\x93NUMPY"
        raise AddonError(f"{path}: " + ("a .npy file (one array), not" if npy else "not")
                         + " a prediction .npz (a zip of arrays with the keys 'rays' and 'distance')")
    try:
        for key, shape in _declared_shapes(path).items():
            if int(np.prod(shape, dtype=np.float64)) > 3 * MAX_PIXELS:
                raise AddonError(f"{path}: key {key!r} declares shape {'×'.join(map(str, shape))}, more than "
                                 f"a {MAX_PIXELS // 1_000_000}-megapixel prediction holds")
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise AddonError(f"{path}: not a readable prediction .npz ({str(exc).splitlines()[0]})") from None
    for key in REQUIRED:
        if key not in arrays:
            raise AddonError(f"{path}: prediction is missing the key {key!r} "
                             "(needs 'rays' H×W×3 and 'distance' H×W)")
    rays = arrays["rays"]
    if rays.ndim != 3 or rays.shape[2] != 3 or min(rays.shape[:2]) < 2:
        raise AddonError(f"{path}: key 'rays' has shape {rays.shape}, expected H×W×3")
    h, w = rays.shape[:2]
    rays = _array(arrays, "rays", path, (h, w, 3), "unit rays").astype(np.float32)
    distance = _array(arrays, "distance", path, (h, w), "metres along each ray").astype(np.float32)
    norm = np.linalg.norm(rays, axis=-1)
    finite = np.isfinite(norm)
    if not finite.any():
        raise AddonError(f"{path}: key 'rays' has no finite ray")
    if np.abs(norm[finite] - 1.0).max() > 1e-2:
        raise AddonError(f"{path}: key 'rays' must hold unit vectors (lengths "
                         f"{norm[finite].min():.3g}–{norm[finite].max():.3g})")
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(distance) & (distance <= 0)
    if bad.any():
        raise AddonError(f"{path}: key 'distance' has {int(bad.sum())} values ≤ 0 (use NaN for no surface)")
    validate.check_distances(distance, f"{path}: key 'distance'")
    # A surface needs a ray: distances where the lens maps none are dropped.
    distance = np.where(finite, distance, np.nan).astype(np.float32)
    confidence = None
    if "confidence" in arrays:
        confidence = _array(arrays, "confidence", path, (h, w), "larger = less reliable").astype(np.float32)
    image = None
    if "image" in arrays:
        image = arrays["image"]
        if image.dtype != np.uint8 or image.shape != (h, w, 3):
            raise AddonError(f"{path}: key 'image' must be uint8 of shape {h}×{w}×3, "
                             f"got {image.dtype} {image.shape}")
    pred = Prediction.from_rays(np.where(finite[..., None], rays, np.nan), distance, image=image,
                                confidence=confidence, source=path)
    for key, size in (("intrinsics", None), ("sh_coeffs", 45)):
        if key in arrays and arrays[key].dtype.kind == "f" and (size is None or arrays[key].size == size):
            setattr(pred, key, np.asarray(arrays[key], np.float64 if key == "intrinsics" else np.float32))
    return pred


def attach_image(pred: Prediction, image_path: str) -> None:
    """Show the photo at `image_path` with a prediction that carries no pixels of its own (the
    materials and the camera background need them). Its size must be the prediction's; with
    pixels of its own, the prediction must still be of this photo (its size, or the size turned
    by a quarter: the worker applies EXIF orientation, Blender does not)."""
    import bpy

    from ..geometry.materials import image_pixels_u8
    try:
        img = bpy.data.images.load(image_path, check_existing=False)
    except RuntimeError as exc:
        raise AddonError(f"{image_path}: Blender cannot read this image ({str(exc).splitlines()[0]})") from None
    try:
        size = tuple(img.size)
        own = pred.image is not None and size[::-1] == (pred.width, pred.height)
        if size != (pred.width, pred.height) and not own:
            raise AddonError(f"{image_path}: the image is {size[0]}×{size[1]} but the prediction "
                             f"is {pred.width}×{pred.height}")
        if pred.image is None:
            pred.image = image_pixels_u8(img)
    finally:
        bpy.data.images.remove(img)
