"""Training samples: reading dataset folders and turning a sample into a training example.

A *sample* is a dict of numpy arrays at its own resolution:
    image (H, W, 3) uint8, rays (H, W, 3) float32 unit OpenCV rays (NaN where unknown),
    distance (H, W) float32 metres along the ray (NaN where unknown), mask (H, W) bool,
    name (str).
Two folder layouts are read:
- the synthetic generator's (`python -m synth`, docs/DATASET.md): `ID.png` +
  `ID.npz` (rays, distance, depth, mask) + `ID.json`;
- the fine-tuning layout of docs/FINETUNE.md: an image, a depth or distance map and a camera JSON
  (or a ray map) per sample.

An *example* is what the network trains on: the sample randomly zoomed and cropped to a training
size (a multiple of 14), maybe mirrored (the rays' x flips with it), photometrically jittered and
normalised like the inference preprocessing.
"""
from __future__ import annotations

import json
import math
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from model.errors import UniK3DError
from model.preprocess import IMAGENET_MEAN, IMAGENET_STD

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".bmp", ".exr")
Sample = dict


# ------------------------------------------------------------------------------ reading

def _load_rgb(path: Path) -> np.ndarray:
    from model.images import load_image
    return load_image(str(path))


def _npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise UniK3DError(f"{path}: not a readable .npz ({exc})") from None


def check_sample(sample: Sample) -> Sample:
    """Validate shapes/dtypes, and fold non-finite or non-positive distances into the mask."""
    name = sample.get("name", "sample")
    img = sample["image"]
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise UniK3DError(f"{name}: image must be H x W x 3 uint8, got {img.shape} {img.dtype}")
    if not img.flags.writeable:   # e.g. np.asarray of a PIL image; torch wants writable memory
        img = img.copy()
    h, w = img.shape[:2]
    rays = np.asarray(sample["rays"], dtype=np.float32)
    if rays.shape != (h, w, 3):
        raise UniK3DError(f"{name}: rays have shape {rays.shape}, expected ({h}, {w}, 3) like the image")
    dist = np.asarray(sample["distance"], dtype=np.float32)
    if dist.shape != (h, w):
        raise UniK3DError(f"{name}: distance has shape {dist.shape}, expected ({h}, {w}) like the image")
    mask = np.asarray(sample.get("mask", np.ones((h, w), bool))).astype(bool)
    if mask.shape != (h, w):
        raise UniK3DError(f"{name}: mask has shape {mask.shape}, expected ({h}, {w})")
    with np.errstate(invalid="ignore"):
        good = np.isfinite(dist) & (dist > 0)
    mask = mask & good
    dist = np.where(good, dist, np.nan).astype(np.float32)
    if not np.isfinite(rays).all(axis=-1).any():
        raise UniK3DError(f"{name}: no pixel has a known ray")
    return {"image": img, "rays": rays, "distance": dist, "mask": mask, "name": name}


def read_dataset_sample(folder: Path, stem: str) -> Sample:
    """A sample of a synthetic set with its meta.json, through training.dataset (docs/DATASET.md)."""
    from .dataset import load_sample
    s = load_sample(folder, stem)
    return check_sample({"image": s["image"], "rays": s["rays"], "distance": s["distance"],
                         "mask": s["mask"], "name": f"{folder.name}/{stem}"})


def read_synth_sample(folder: Path, stem: str) -> Sample:
    """ID.png + ID.npz without a meta.json (a partial or hand-made set): only rays, distance
    and (optionally) mask are needed."""
    arrays = _npz(folder / f"{stem}.npz")
    missing = [k for k in ("rays", "distance") if k not in arrays]
    if missing:
        raise UniK3DError(f"{folder / (stem + '.npz')}: missing array {missing[0]!r}")
    image = _load_rgb(folder / f"{stem}.png")
    return check_sample({"image": image, "rays": arrays["rays"], "distance": arrays["distance"],
                         "mask": arrays.get("mask", np.isfinite(arrays["distance"])),
                         "name": f"{folder.name}/{stem}"})


def _find_image(folder: Path, stem: str) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        for s in (suffix, suffix.upper()):
            p = folder / f"{stem}{s}"
            if p.is_file():
                return p
    return None


def _read_map(path: Path, scale: float) -> np.ndarray:
    """A depth/distance map: .npy float (metres), or a 16-bit PNG scaled by `scale`."""
    if path.suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise UniK3DError(f"{path}: not a readable .npy ({exc})") from None
    else:
        from PIL import Image
        try:
            with Image.open(path) as im:
                arr = np.array(im)
        except OSError as exc:
            raise UniK3DError(f"{path}: not a readable image ({exc})") from None
        if arr.dtype not in (np.uint16, np.int32, np.uint8) and not np.issubdtype(arr.dtype, np.floating):
            raise UniK3DError(f"{path}: unsupported map dtype {arr.dtype}")
    arr = np.squeeze(np.asarray(arr))
    if arr.ndim != 2:
        raise UniK3DError(f"{path}: expected a single-channel H x W map, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise UniK3DError(f"{path}: unsupported map dtype {arr.dtype}")
    return arr.astype(np.float32) * np.float32(scale)


def read_finetune_sample(folder: Path, stem: str) -> Sample:
    """One sample of the docs/FINETUNE.md layout."""
    from model.cameras import camera_from_json
    image_path = _find_image(folder, stem)
    if image_path is None:
        raise UniK3DError(f"{folder / stem}: no image ({'/'.join(IMAGE_SUFFIXES)})")
    image = _load_rgb(image_path)
    h, w = image.shape[:2]
    meta_path = folder / f"{stem}.json"
    meta: dict = {}
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise UniK3DError(f"{meta_path}: not readable JSON ({type(exc).__name__})") from None
        if not isinstance(meta, dict):
            raise UniK3DError(f"{meta_path}: expected a JSON object")
    scale = float(meta.get("depth_scale", 1.0))
    rays_path = folder / f"{stem}.rays.npy"
    if rays_path.is_file():
        rays = np.load(rays_path, allow_pickle=False).astype(np.float32)
        if rays.shape != (h, w, 3):
            raise UniK3DError(f"{rays_path}: shape {rays.shape}, expected ({h}, {w}, 3) like {image_path.name}")
    else:
        cam = meta.get("camera", meta if "name" in meta else None)
        if cam is None:
            raise UniK3DError(f"{meta_path}: needs a \"camera\" {{\"name\", \"params\"}} (or give {rays_path.name})")
        camera = camera_from_json(cam)
        size = meta.get("camera_size")
        if size is not None and tuple(size) != (w, h):
            # Camera given for another resolution of the same image: scale it (square pixels).
            factor = w / float(size[0])
            if abs(h / float(size[1]) - factor) > 1e-3:
                raise UniK3DError(f"{meta_path}: camera_size {size} is not a rescale of the image {w}x{h}")
            camera = camera.resize(factor)
        rays = torch.as_tensor(camera.get_rays(h, w)).permute(1, 2, 0).numpy().astype(np.float32)
    norm = np.linalg.norm(rays, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        rays = np.where(norm > 1e-6, rays / norm, np.nan).astype(np.float32)
    dist = None
    for kind in ("distance", "depth"):
        for suffix in (".npy", ".png", ".tif", ".tiff"):
            p = folder / f"{stem}.{kind}{suffix}"
            if p.is_file():
                m = _read_map(p, scale)
                if m.shape != (h, w):
                    raise UniK3DError(f"{p}: shape {m.shape}, expected ({h}, {w}) like {image_path.name}")
                if kind == "depth":
                    # z-depth -> distance along the unit ray; rays at or behind z = 0 have none.
                    z = rays[..., 2]
                    with np.errstate(invalid="ignore", divide="ignore"):
                        m = np.where(z > 1e-3, m / z, np.nan)
                dist = m.astype(np.float32)
                break
        if dist is not None:
            break
    if dist is None:
        raise UniK3DError(f"{folder / stem}: no {stem}.depth.npy/.png or {stem}.distance.npy/.png")
    with np.errstate(invalid="ignore"):
        mask = np.isfinite(dist) & (dist > 0)
    mask_path = folder / f"{stem}.mask.png"
    if mask_path.is_file():
        from PIL import Image
        with Image.open(mask_path) as im:
            extra = np.array(im.convert("L")) > 127
        if extra.shape != (h, w):
            raise UniK3DError(f"{mask_path}: shape {extra.shape}, expected ({h}, {w})")
        mask &= extra
    return check_sample({"image": image, "rays": rays, "distance": dist, "mask": mask,
                         "name": f"{folder.name}/{stem}"})


def shrink(sample: Sample, max_side: int) -> Sample:
    """The sample downscaled so that its longer side is at most `max_side` (image antialiased,
    rays bilinear and renormalised, distances and mask nearest), so that big photos neither fill
    the memory cache nor get resized from full resolution at every step."""
    h, w = sample["image"].shape[:2]
    if max(h, w) <= max_side:
        return sample
    f = max_side / max(h, w)
    hw = (max(1, round(h * f)), max(1, round(w * f)))
    img = torch.from_numpy(np.ascontiguousarray(sample["image"])).permute(2, 0, 1).float()[None]
    img = _resize(img, hw, "bilinear").round().clamp(0, 255).to(torch.uint8)[0].permute(1, 2, 0)
    rays = torch.from_numpy(np.ascontiguousarray(sample["rays"])).permute(2, 0, 1)[None]
    known = torch.isfinite(rays).all(dim=1, keepdim=True)
    rays = _resize(torch.where(known, rays, torch.zeros_like(rays)), hw, "bilinear")[0]
    known = (_resize(known.float(), hw, "bilinear") > 0.999)[0]
    rays = rays / torch.linalg.vector_norm(rays, dim=0, keepdim=True).clamp(min=1e-6)
    rays = torch.where(known, rays, torch.full_like(rays, float("nan"))).permute(1, 2, 0)
    dist = _resize(torch.from_numpy(np.ascontiguousarray(sample["distance"]))[None, None], hw, "nearest")[0, 0]
    mask = _resize(torch.from_numpy(np.ascontiguousarray(sample["mask"])).float()[None, None], hw,
                   "nearest")[0, 0] > 0.5
    return check_sample({"image": img.numpy(), "rays": rays.numpy(), "distance": dist.numpy(),
                         "mask": mask.numpy(), "name": sample["name"]})


@dataclass
class SampleSet:
    """Lazily read samples of one or more folders, kept in memory once read (downscaled to
    `max_side` first, when set)."""
    entries: list[tuple[Callable[[Path, str], Sample], Path, str]]
    aspects: list[float]
    cache: bool = True
    max_side: int | None = None

    def __post_init__(self) -> None:
        self._cache: dict[int, Sample] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> Sample:
        if i in self._cache:
            return self._cache[i]
        reader, folder, stem = self.entries[i]
        sample = reader(folder, stem)
        if self.max_side:
            sample = shrink(sample, self.max_side)
        if self.cache:
            self._cache[i] = sample
        return sample

    @classmethod
    def from_samples(cls, samples: Sequence[Sample]) -> "SampleSet":
        checked = [check_sample(s) for s in samples]
        made = cls([(lambda f, s, x=x: x, Path("."), x["name"]) for x in checked],
                   [x["image"].shape[1] / x["image"].shape[0] for x in checked])
        made._cache = dict(enumerate(checked))
        return made


def _image_aspect(path: Path) -> float:
    from PIL import Image
    try:
        with Image.open(path) as im:
            w, h = im.size
            # EXIF orientations 5-8 rotate by 90°: the image as loaded is h x w.
            if im.getexif().get(0x0112, 1) in (5, 6, 7, 8):
                w, h = h, w
    except OSError as exc:
        raise UniK3DError(f"{path}: not a readable image ({exc})") from None
    return w / h


def scan_folder(folder: str | Path, cache: bool = True, groups: Sequence[str] | None = None) -> SampleSet:
    """All samples of a dataset folder: a synthetic set (meta.json, read with training.dataset,
    optionally only some camera `groups`), bare ID.png + ID.npz pairs, or the fine-tuning
    layout. Nothing heavy is read here except image headers."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UniK3DError(f"{folder}: no such folder")
    entries: list = []
    aspects: list[float] = []
    if (folder / "meta.json").is_file():
        from .dataset import list_samples
        try:
            meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
            sizes = {e["id"]: e.get("size") for e in meta.get("samples", [])}
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            sizes = {}   # list_samples below says what is wrong with it
        for stem in list_samples(folder, groups):
            entries.append((read_dataset_sample, folder, stem))
            size = sizes.get(stem)
            aspects.append(size[0] / size[1] if size else _image_aspect(folder / f"{stem}.png"))
        return SampleSet(entries, aspects, cache)
    if groups:
        raise UniK3DError(f"{folder}: --groups needs a synthetic set with a meta.json")
    synth = sorted(p.stem for p in folder.glob("*.npz") if (folder / f"{p.stem}.png").is_file())
    if synth:
        for stem in synth:
            entries.append((read_synth_sample, folder, stem))
            aspects.append(_image_aspect(folder / f"{stem}.png"))
    else:
        stems = sorted({p.name.split(".")[0] for p in folder.iterdir()
                        if p.is_file() and (".depth." in p.name or ".distance." in p.name)})
        for stem in stems:
            image = _find_image(folder, stem)
            if image is None:
                raise UniK3DError(f"{folder / stem}: depth/distance map without an image")
            entries.append((read_finetune_sample, folder, stem))
            aspects.append(_image_aspect(image))
    if not entries:
        raise UniK3DError(f"{folder}: no training samples (expected ID.png + ID.npz, or "
                          "NAME.jpg + NAME.depth.npy + NAME.json; see docs/FINETUNE.md)")
    return SampleSet(entries, aspects, cache)


def scan_folders(folders: Sequence[str | Path], cache: bool = True,
                 groups: Sequence[str] | None = None) -> SampleSet:
    sets = [scan_folder(f, cache, groups) for f in folders]
    return SampleSet([e for s in sets for e in s.entries], [a for s in sets for a in s.aspects], cache)


# -------------------------------------------------------------------------- augmenting

@dataclass(frozen=True)
class Augment:
    zoom: tuple[float, float] = (1.0, 1.4)   # crop covers 1/zoom of the (aspect-fitted) image
    full_view: float = 0.3                   # probability of zoom 1 (the whole image, if it fits)
    hflip: float = 0.5
    jitter: float = 0.3                      # brightness / contrast / saturation ±
    gamma: float = 0.3                       # gamma in [1/(1+g), 1+g]
    grayscale: float = 0.1


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """"224x168,280x140" (WIDTHxHEIGHT, multiples of 14) -> [(H, W), ...]."""
    sizes = []
    for part in str(text).split(","):
        part = part.strip().lower()
        try:
            w, h = (int(v) for v in part.split("x"))
        except ValueError:
            raise UniK3DError(f"--size {part!r}: expected WIDTHxHEIGHT, e.g. 224x168") from None
        if w % 14 or h % 14 or w < 28 or h < 28:
            raise UniK3DError(f"--size {part}: width and height must be multiples of 14, at least 28")
        sizes.append((h, w))
    if not sizes:
        raise UniK3DError("--size: no size given")
    return sizes


def _resize(x: torch.Tensor, hw: tuple[int, int], mode: str) -> torch.Tensor:
    if tuple(x.shape[-2:]) == hw:
        return x
    if mode == "nearest":
        return F.interpolate(x, size=hw, mode="nearest-exact")
    down = hw[0] < x.shape[-2] or hw[1] < x.shape[-1]
    return F.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=down)


def _photometric(img: torch.Tensor, aug: Augment, rng: np.random.Generator) -> torch.Tensor:
    """img (3, H, W) in [0, 1]."""
    if aug.jitter > 0:
        j = aug.jitter
        img = img * float(rng.uniform(1 - j, 1 + j))
        mean = img.mean()
        img = (img - mean) * float(rng.uniform(1 - j, 1 + j)) + mean
        gray = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]).unsqueeze(0)
        img = (img - gray) * float(rng.uniform(1 - j, 1 + j)) + gray
        img = img.clamp(0, 1)
    if aug.gamma > 0:
        g = math.exp(rng.uniform(-math.log1p(aug.gamma), math.log1p(aug.gamma)))
        img = img.clamp(min=0) ** g
    if aug.grayscale > 0 and rng.random() < aug.grayscale:
        img = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]).expand(3, -1, -1)
    return img.clamp(0, 1)


def make_example(sample: Sample, out_hw: tuple[int, int], rng: np.random.Generator,
                 aug: Augment | None = None) -> dict[str, torch.Tensor]:
    """One training example at `out_hw` = (H, W): image (3, H, W) normalised, rays (3, H, W)
    (NaN where unknown), distance (1, H, W) (NaN where unknown), mask (1, H, W) bool."""
    aug = aug or Augment(zoom=(1.0, 1.0), full_view=1.0, hflip=0.0, jitter=0.0, gamma=0.0, grayscale=0.0)
    H, W = out_hw
    h, w = sample["image"].shape[:2]
    zoom = 1.0 if rng.random() < aug.full_view else float(rng.uniform(*aug.zoom))
    # Smallest scale that covers the output (a crop, never padding), times the zoom.
    s = max(H / h, W / w) * zoom
    rh, rw = max(H, int(math.ceil(h * s - 1e-6))), max(W, int(math.ceil(w * s - 1e-6)))
    img = torch.from_numpy(np.ascontiguousarray(sample["image"])).permute(2, 0, 1).float()[None] / 255.0
    rays = torch.from_numpy(np.ascontiguousarray(sample["rays"])).permute(2, 0, 1)[None]
    known = torch.isfinite(rays).all(dim=1, keepdim=True)
    dist = torch.from_numpy(np.ascontiguousarray(sample["distance"]))[None, None]
    mask = torch.from_numpy(np.ascontiguousarray(sample["mask"]))[None, None]
    img = _resize(img, (rh, rw), "bilinear")
    # Rays: bilinear on the known ones; a pixel stays known only if all its sources were.
    rays = _resize(torch.where(known, rays, torch.zeros_like(rays)), (rh, rw), "bilinear")
    known = _resize(known.float(), (rh, rw), "bilinear") > 0.999
    # Distances: nearest, so that no depth is invented across object edges.
    dist = _resize(dist, (rh, rw), "nearest")
    mask = _resize(mask.float(), (rh, rw), "nearest") > 0.5
    top = int(rng.integers(0, rh - H + 1))
    left = int(rng.integers(0, rw - W + 1))
    crop = (slice(None), slice(None), slice(top, top + H), slice(left, left + W))
    img, rays, known, dist, mask = img[crop][0], rays[crop][0], known[crop][0], dist[crop][0], mask[crop][0]
    rays = rays / torch.linalg.vector_norm(rays, dim=0, keepdim=True).clamp(min=1e-6)
    rays = torch.where(known, rays, torch.full_like(rays, float("nan")))
    if aug.hflip > 0 and rng.random() < aug.hflip:
        img, rays, dist, mask = img.flip(-1), rays.flip(-1), dist.flip(-1), mask.flip(-1)
        rays = rays * torch.tensor([-1.0, 1.0, 1.0]).view(3, 1, 1)   # mirror: x -> -x
    img = _photometric(img, aug, rng)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    mask = mask & torch.isfinite(dist) & (torch.nan_to_num(dist, nan=0.0) > 0)
    return {"image": ((img - mean) / std).contiguous(), "rays": rays.contiguous(),
            "distance": dist.contiguous(), "mask": mask.contiguous()}


def bucket_of(aspect: float, sizes: Sequence[tuple[int, int]]) -> int:
    """Index of the training size whose W/H is closest (in log) to `aspect`."""
    return min(range(len(sizes)), key=lambda i: abs(math.log(aspect) - math.log(sizes[i][1] / sizes[i][0])))


class Batcher:
    """Random batches: a sample picks the batch's size (the size with the nearest aspect), and
    the batch is filled with samples of the same aspect bucket, so that panoramas train at
    panorama shapes and photos at photo shapes.

    With `mix` > 0, that fraction of the batches is filled from every sample instead, each
    cropped to the batch's shape (a 4:3 window of a panorama, a 2:1 band of a photo), so that
    a batch's gradient compares cameras of one shape rather than pushing all of them one way.
    (It did not rescue the demo model's camera head; see model/weights_demo/README.md.)"""

    def __init__(self, samples: SampleSet, sizes: Sequence[tuple[int, int]], batch_size: int,
                 aug: Augment, seed: int = 0, mix: float = 0.0) -> None:
        self.samples, self.sizes, self.batch_size, self.aug = samples, list(sizes), batch_size, aug
        self.mix = float(mix)
        self.rng = np.random.default_rng(seed)
        buckets: dict[int, list[int]] = {}
        for i, a in enumerate(samples.aspects):
            buckets.setdefault(bucket_of(a, self.sizes), []).append(i)
        self.buckets = buckets
        self.bucket_of_sample = [bucket_of(a, self.sizes) for a in samples.aspects]

    def next(self) -> dict[str, torch.Tensor]:
        anchor = int(self.rng.integers(len(self.samples)))
        b = self.bucket_of_sample[anchor]
        pool = self.buckets[b]
        if self.mix > 0 and len(self.sizes) > 1 and self.rng.random() < self.mix:
            b = int(self.rng.integers(len(self.sizes)))
            pool = range(len(self.samples))
        picks = [anchor] + [int(pool[j]) for j in self.rng.integers(0, len(pool), self.batch_size - 1)]
        examples = [make_example(self.samples[i], self.sizes[b], self.rng, self.aug) for i in picks]
        return {k: torch.stack([e[k] for e in examples]) for k in examples[0]}

    def state(self) -> str:
        return json.dumps(self.rng.bit_generator.state)

    def set_state(self, text: str) -> None:
        self.rng.bit_generator.state = json.loads(text)


class Prefetcher:
    """Makes the batches of a Batcher in a background thread (torch's resize ops release the
    GIL), `depth` ahead. Each batch carries the data-RNG state after it was drawn, so a
    checkpoint records exactly where the consumed stream stands and a resumed run repeats it."""

    def __init__(self, batcher: Batcher, depth: int = 2) -> None:
        self.batcher = batcher
        self.consumed_state = batcher.state()
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="unik3d-batches", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = (self.batcher.next(), self.batcher.state(), None)
            except BaseException as exc:   # handed to the consumer, which raises it
                item = (None, None, exc)
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if item[2] is not None:
                return

    def next(self) -> dict[str, torch.Tensor]:
        batch, state, exc = self._queue.get()
        if exc is not None:
            raise exc
        self.consumed_state = state
        return batch

    def state(self) -> str:
        return self.consumed_state

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
