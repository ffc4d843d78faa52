"""`Prediction`: the numpy-only container of one UniK3D result, as the worker writes it (.npz).

Arrays follow docs/ARCHITECTURE.md: OpenCV camera frame (x right, y down, z forward), metres,
H×W at the input image size. Nothing here imports bpy, so it is usable anywhere.
"""
from __future__ import annotations

import math
import os
import struct
import zipfile
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import AddonError
from .lens.camera_fit import RayField
from .lens.ray_grid import check_net_map

# Keys a worker .npz must hold; the rest (image, intrinsics, sh_coeffs, net_hw, net_rays,
# paddings) are optional so that a prediction made from rays alone, by another tool or by an
# older worker, still builds. Without net_rays the exact rig stores the full-size rays instead.
_REQUIRED = ("points", "rays", "distance")


def read_npz(path: str) -> dict[str, np.ndarray]:
    """The arrays of an .npz. Stored (uncompressed) members, as the worker writes them, are read
    straight from the file into their arrays: `np.load` goes through zipfile in small chunks with
    a CRC over every byte, twice the time for a 12 MP prediction. Compressed members go the usual
    way. Pickled (object) arrays are refused, as with `allow_pickle=False`."""
    arrays: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        for info in zf.infolist():
            key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            if info.compress_type != zipfile.ZIP_STORED:
                with zf.open(info) as member:
                    arrays[key] = np.lib.format.read_array(member, allow_pickle=False)
                continue
            fh.seek(info.header_offset)
            local = fh.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"member {info.filename} has no local header")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            fh.seek(info.header_offset + 30 + name_len + extra_len)
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            if dtype.hasobject:
                raise ValueError(f"{key} holds Python objects")
            count = math.prod(shape)
            arr = np.fromfile(fh, dtype=dtype, count=count)
            if arr.size != count:
                raise ValueError(f"{key} is truncated")
            arrays[key] = arr.reshape(shape, order="F" if fortran else "C")
    return arrays


def fov_grids(height: int, width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (rows, cols) grids whose rays `fov_deg` reads without intrinsics: the centre row's
    two ends and the centre column's."""
    return [(np.array([height // 2]), np.array([0, width - 1])),
            (np.array([0, height - 1]), np.array([width // 2]))]


def _gather(arr: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """arr at the grid rows × cols; the array itself when the grid is every pixel."""
    h, w = arr.shape[:2]
    if len(rows) == h and len(cols) == w and np.array_equal(rows, np.arange(h)) \
            and np.array_equal(cols, np.arange(w)):
        return arr
    return arr[np.asarray(rows)[:, None], np.asarray(cols)[None, :]]


class PixelSource:
    """What a build reads of a prediction, whether it holds every pixel (`Prediction`) or only
    the pixels the build reads (`SampledPrediction`): the values of a grid of pixels, a
    full-size array, the ray field for the camera fit, the distance range."""
    height: int
    width: int
    image: np.ndarray | None
    intrinsics: np.ndarray | None
    net_rays: np.ndarray | None
    paddings: tuple[int, int, int, int] | None
    source: str

    def values(self, key: str, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """`key` (points, rays, distance, depth, confidence) at the pixels rows × cols."""
        raise NotImplementedError

    def full(self, key: str) -> np.ndarray:
        """The full-size (H, W, …) array `key`."""
        raise NotImplementedError

    def ray_field(self) -> Any:
        """What `fit_camera` and the exact rig take: the (H, W, 3) rays or a `RayField`."""
        raise NotImplementedError

    def distance_range(self) -> tuple[float, float] | None:
        """(nearest, farthest) finite positive distance, None when there is none."""
        raise NotImplementedError

    def distance_median(self) -> float | None:
        """The median finite positive distance, None when there is none."""
        raise NotImplementedError

    def fov_deg(self) -> tuple[float, float]:
        """(horizontal, vertical) field of view in degrees: the network's own estimate when the
        prediction carries intrinsics, else the angular span of the rays through the centre row
        and column."""
        if self.intrinsics is not None and self.intrinsics.size >= 2 and np.all(np.isfinite(self.intrinsics[:2])):
            return math.degrees(float(self.intrinsics[0])), math.degrees(float(self.intrinsics[1]))

        def span(pair: np.ndarray) -> float:
            a, b = pair.reshape(2, 3)
            return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))

        across, down = (self.values("rays", r, c) for r, c in fov_grids(self.height, self.width))
        return span(across), span(down)


@dataclass
class Prediction(PixelSource):
    points: np.ndarray                    # (H,W,3) float32, OpenCV camera frame, metres
    rays: np.ndarray                      # (H,W,3) float32, unit
    distance: np.ndarray                  # (H,W) float32, |points|
    depth: np.ndarray                     # (H,W) float32, points z
    confidence: np.ndarray                # (H,W) float32, larger = less reliable
    image: np.ndarray | None = None       # (H,W,3) uint8 RGB as the model saw it (EXIF-rotated)
    intrinsics: np.ndarray | None = None  # (4,) hFoV, vFoV (radians), cx, cy at network resolution
    sh_coeffs: np.ndarray | None = None   # (15,3)
    net_rays: np.ndarray | None = None    # (Hn,Wn,3) float32 rays on the network grid …
    paddings: tuple[int, int, int, int] | None = None  # … and the input's (left, right, top, bottom)
    source: str = ""                      # where it came from (for messages and custom properties)

    def __post_init__(self) -> None:
        self.points = np.ascontiguousarray(self.points, dtype=np.float32)
        self.rays = np.ascontiguousarray(self.rays, dtype=np.float32)
        self.distance = np.ascontiguousarray(self.distance, dtype=np.float32)
        self.depth = np.ascontiguousarray(self.depth, dtype=np.float32)
        self.confidence = np.ascontiguousarray(self.confidence, dtype=np.float32)
        where = self.source or "prediction"
        if self.points.ndim != 3 or self.points.shape[2] != 3 or min(self.points.shape[:2]) < 1:
            raise AddonError(f"{where}: points must be H×W×3, got shape {self.points.shape}")
        h, w = self.points.shape[:2]
        for name, arr, shape in (("rays", self.rays, (h, w, 3)), ("distance", self.distance, (h, w)),
                                 ("depth", self.depth, (h, w)), ("confidence", self.confidence, (h, w))):
            if arr.shape != shape:
                raise AddonError(f"{where}: {name} has shape {arr.shape}, expected {shape}")
        if self.image is not None:
            img = np.asarray(self.image)
            if img.ndim == 2:
                img = np.repeat(img[:, :, None], 3, axis=2)
            if img.shape[:2] != (h, w) or img.ndim != 3 or img.shape[2] < 3:
                raise AddonError(f"{where}: image has shape {img.shape}, expected {(h, w, 3)}")
            if img.dtype != np.uint8:
                raise AddonError(f"{where}: image must be uint8, got {img.dtype}")
            self.image = np.ascontiguousarray(img[:, :, :3])
        if self.intrinsics is not None:
            self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64).reshape(-1)
        if (self.net_rays is None) != (self.paddings is None):
            raise AddonError(f"{where}: net_rays and paddings come together (one is missing)")
        if self.net_rays is not None:
            self.net_rays, self.paddings = check_net_map(self.net_rays, self.paddings, h, w, where)

    @property
    def height(self) -> int:
        return int(self.points.shape[0])

    @property
    def width(self) -> int:
        return int(self.points.shape[1])

    def values(self, key: str, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return _gather(self.full(key), rows, cols)

    def full(self, key: str) -> np.ndarray:
        return getattr(self, key)

    def ray_field(self) -> np.ndarray:
        return self.rays

    def distance_range(self) -> tuple[float, float] | None:
        # Reduced in place: no full-size copy of the distances.
        d = self.distance
        ok = (d > 0) & (d < np.inf)
        if not ok.any():
            return None
        return float(np.min(d, where=ok, initial=np.inf)), float(np.max(d, where=ok, initial=0.0))

    def distance_median(self) -> float | None:
        finite = self.distance[np.isfinite(self.distance) & (self.distance > 0)]
        return float(np.median(finite)) if finite.size else None

    @classmethod
    def from_rays(cls, rays: np.ndarray, distance: np.ndarray, *, image: np.ndarray | None = None,
                  confidence: np.ndarray | None = None, source: str = "",
                  net_rays: np.ndarray | None = None,
                  paddings: tuple[int, int, int, int] | None = None) -> "Prediction":
        """A prediction from unit rays and radial distances (what tests and other tools use);
        `net_rays` + `paddings`: the network-grid rays `rays` were resized from, if any."""
        rays = np.asarray(rays, dtype=np.float32)
        distance = np.asarray(distance, dtype=np.float32)
        norm = np.linalg.norm(rays, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            rays = rays / np.maximum(norm, 1e-12)
        points = rays * distance[..., None]
        if confidence is None:
            confidence = np.zeros(distance.shape, np.float32)
        return cls(points=points, rays=rays, distance=distance, depth=points[..., 2],
                   confidence=confidence, image=image, source=source, net_rays=net_rays,
                   paddings=paddings)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Prediction":
        """Read a worker/`python -m model` .npz; a missing or malformed file raises AddonError."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise AddonError(f"{path}: prediction file not found")
        try:
            arrays = read_npz(path)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, struct.error) as exc:
            raise AddonError(f"{path}: not a readable prediction .npz ({exc})") from None
        missing = [k for k in _REQUIRED if k not in arrays]
        if missing:
            raise AddonError(f"{path}: prediction is missing {', '.join(missing)}")
        points = arrays["points"]
        distance = arrays["distance"]
        return cls(
            points=points,
            rays=arrays["rays"],
            distance=distance,
            depth=arrays.get("depth", points[..., 2] if points.ndim == 3 else points),
            confidence=arrays.get("confidence", np.zeros(np.shape(distance), np.float32)),
            image=arrays.get("image"),
            intrinsics=arrays.get("intrinsics"),
            sh_coeffs=arrays.get("sh_coeffs"),
            net_rays=arrays.get("net_rays"),
            paddings=arrays.get("paddings"),
            source=path,
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write the same layout `Prediction.load` reads (and the worker writes)."""
        arrays = {"points": self.points, "rays": self.rays, "distance": self.distance,
                  "depth": self.depth, "confidence": self.confidence}
        for key in ("image", "intrinsics", "sh_coeffs", "net_rays", "paddings"):
            value = getattr(self, key)
            if value is not None:
                arrays[key] = np.asarray(value)
        np.savez(path, **arrays)


# Per-pixel arrays a sampled prediction may carry, and their shape after (H, W).
_PIXEL_KEYS = {"points": (3,), "rays": (3,), "distance": (), "depth": (), "confidence": ()}


class SampledPrediction(PixelSource):
    """A prediction as the worker's `sample` reply carries it: only the pixels a build reads.

    `grids`: (rows, cols, {key: (len(rows), len(cols), …) array}), the official full-size
    values at those pixels; `full`: whole (H, W, …) arrays sent as they are (the floor fit's
    points and confidence); the network ray map, the intrinsics and the distance statistics of
    the whole prediction (nearest, farthest, median). The worker sends samples only when every
    pixel has a finite point, ray and distance (> 0), so nothing needs a full-size validity
    mask: `ray_field()` says every pixel has a ray. Asking for values it was not sent is an
    AddonError naming them."""

    def __init__(self, height: int, width: int, grids: list[tuple[np.ndarray, np.ndarray, dict]], *,
                 full: dict[str, np.ndarray] | None = None, image: np.ndarray | None = None,
                 intrinsics: np.ndarray | None = None, sh_coeffs: np.ndarray | None = None,
                 net_rays: np.ndarray | None = None, paddings=None,
                 distance_stats: tuple[float, float, float] | None = None, source: str = "") -> None:
        self.height, self.width, self.source = int(height), int(width), source
        where = source or "prediction"
        if self.height < 1 or self.width < 1:
            raise AddonError(f"{where}: size {self.width}×{self.height} must be at least 1×1")
        self.grids = []
        for rows, cols, arrays in grids:
            rows, cols = np.asarray(rows, np.int64).reshape(-1), np.asarray(cols, np.int64).reshape(-1)
            if (rows.size and (rows.min() < 0 or rows.max() >= self.height)) or \
                    (cols.size and (cols.min() < 0 or cols.max() >= self.width)):
                raise AddonError(f"{where}: a sampled grid lies outside the {self.width}×{self.height} picture")
            checked = {}
            for key, arr in arrays.items():
                checked[key] = _pixel_array(key, arr, (len(rows), len(cols)), where)
            self.grids.append((rows, cols, checked))
        self._full = {k: _pixel_array(k, v, (self.height, self.width), where) for k, v in (full or {}).items()}
        if image is not None:
            img = np.asarray(image)
            if img.shape != (self.height, self.width, 3) or img.dtype != np.uint8:
                raise AddonError(f"{where}: image has shape {img.shape} ({img.dtype}), expected "
                                 f"{(self.height, self.width, 3)} uint8")
            image = np.ascontiguousarray(img)
        self.image = image
        self.intrinsics = None if intrinsics is None else np.asarray(intrinsics, np.float64).reshape(-1)
        self.sh_coeffs = sh_coeffs
        if (net_rays is None) != (paddings is None):
            raise AddonError(f"{where}: net_rays and paddings come together (one is missing)")
        self.net_rays, self.paddings = (None, None) if net_rays is None else \
            check_net_map(net_rays, paddings, self.height, self.width, where)
        self.stats = tuple(float(v) for v in distance_stats) if distance_stats is not None else None

    def values(self, key: str, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        rows, cols = np.asarray(rows), np.asarray(cols)
        for g_rows, g_cols, arrays in self.grids:
            if key in arrays and np.array_equal(g_rows, rows) and np.array_equal(g_cols, cols):
                return arrays[key]
        if key in self._full:
            return _gather(self._full[key], rows, cols)
        raise AddonError(f"{self.source or 'prediction'}: {key} at a {len(rows)}×{len(cols)} grid of "
                         "pixels was not sent by the worker")

    def full(self, key: str) -> np.ndarray:
        if key not in self._full:
            raise AddonError(f"{self.source or 'prediction'}: the full-size {key} was not sent by the worker")
        return self._full[key]

    def ray_field(self) -> RayField:
        """What `fit_camera` and the exact rig take: every pixel has a ray, read per grid."""
        return RayField(self.height, self.width, lambda r, c: self.values("rays", r, c))

    def distance_range(self) -> tuple[float, float] | None:
        if self.stats is None:
            raise AddonError(f"{self.source or 'prediction'}: the distance range was not sent by the worker")
        return self.stats[0], self.stats[1]

    def distance_median(self) -> float | None:
        if self.stats is None or not math.isfinite(self.stats[2]):
            raise AddonError(f"{self.source or 'prediction'}: the median distance was not sent by the worker")
        return self.stats[2]

    @classmethod
    def load(cls, path: str | os.PathLike, *, image: np.ndarray | None = None,
             source: str = "") -> "SampledPrediction":
        """Read a worker's `sample` file (docs/ARCHITECTURE.md); `image`: the decoded pixels,
        when the file does not carry them."""
        path = os.fspath(path)
        try:
            arrays = read_npz(path)
        except (OSError, ValueError, zipfile.BadZipFile, EOFError, struct.error) as exc:
            raise AddonError(f"{path}: not a readable prediction sample ({exc})") from None
        if "size" not in arrays or np.size(arrays["size"]) != 2:
            raise AddonError(f"{path}: prediction sample without its size")
        h, w = (int(v) for v in arrays["size"])
        grids = []
        k = 0
        while f"grid{k}_rows" in arrays:
            prefix = f"grid{k}_"
            values = {name[len(prefix):]: arr for name, arr in arrays.items()
                      if name.startswith(prefix) and name[len(prefix):] in _PIXEL_KEYS}
            grids.append((arrays[prefix + "rows"], arrays[prefix + "cols"], values))
            k += 1
        stats = arrays.get("distance_stats")
        return cls(h, w, grids, full={key: arrays[key] for key in _PIXEL_KEYS if key in arrays},
                   image=arrays.get("image", image), intrinsics=arrays.get("intrinsics"),
                   sh_coeffs=arrays.get("sh_coeffs"), net_rays=arrays.get("net_rays"),
                   paddings=arrays.get("paddings"),
                   distance_stats=None if stats is None else tuple(np.asarray(stats).reshape(-1)[:3]),
                   source=source or path)


def _pixel_array(key: str, arr, size: tuple[int, int], where: str) -> np.ndarray:
    """A per-pixel array of `key` (see _PIXEL_KEYS) over `size` as float32, or AddonError."""
    if key not in _PIXEL_KEYS:
        raise AddonError(f"{where}: unknown per-pixel array {key!r}")
    arr = np.asarray(arr)
    shape = size + _PIXEL_KEYS[key]
    if arr.shape != shape:
        raise AddonError(f"{where}: {key} has shape {arr.shape}, expected {shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)
