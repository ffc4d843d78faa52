"""Reader of the synthetic dataset folder written by `python -m synth`
(format: docs/DATASET.md). numpy (+ pillow for the PNG) only; torch is never imported here.

    from training.dataset import SynthDataset
    ds = SynthDataset("data/synth")            # all samples, or groups=("fisheye",)
    s = ds[0]   # {"id", "image", "rays", "distance", "depth", "mask", "object_index", "info", ...}
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import numpy as np

from model.errors import UniK3DError
from model.images import load_image

FORMAT = "unik3d-synth"
ARRAY_KEYS = ("rays", "distance", "depth", "mask", "object_index")
# Default maximum depth (m) per scene layout for the metrics (F_A thresholds go up to max/20 and
# farther GT is ignored). CHOICE: the synthetic set mixes rooms and streets, so each layout is
# treated as its own "dataset", with the caps of the official indoor (10 m, NYU/ScanNet) and
# outdoor (80 m, KITTI) benchmarks.
MAX_DEPTH = {"room": 10.0, "outdoor": 80.0}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UniK3DError(f"{path}: not a readable JSON file ({exc})") from None


def list_samples(root: str | Path, groups: Iterable[str] | None = None) -> list[str]:
    """Sample ids of a dataset folder (from meta.json, else every ID.npz with its .png/.json)."""
    root = Path(root)
    if not root.is_dir():
        raise UniK3DError(f"{root}: dataset folder not found")
    meta_path = root / "meta.json"
    if meta_path.exists():
        meta = _read_json(meta_path)
        if meta.get("format") != FORMAT:
            raise UniK3DError(f"{meta_path}: not a {FORMAT} dataset (format={meta.get('format')!r})")
        entries = [(e["id"], e.get("group")) for e in meta.get("samples", [])]
    else:
        entries = [(p.stem, None) for p in sorted(root.glob("*.npz"))]
    wanted = set(groups) if groups is not None else None
    ids = []
    for sid, group in entries:
        if wanted is not None:
            if group is None:
                group = _read_json(root / f"{sid}.json").get("group")
            if group not in wanted:
                continue
        ids.append(sid)
    if not ids:
        raise UniK3DError(f"{root}: no samples found" + (f" in groups {sorted(wanted)}" if wanted else ""))
    return ids


def load_sample(root: str | Path, sample_id: str) -> dict:
    """One sample: image (H,W,3) uint8, rays (H,W,3) float32 (NaN where none), distance and
    depth (H,W) float32 (NaN where no surface), mask (H,W) bool, object_index (H,W) uint16,
    info (the sample's JSON), group, metric_group, camera (official JSON or None), max_depth."""
    root = Path(root)
    npz_path = root / f"{sample_id}.npz"
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            missing = [k for k in ARRAY_KEYS if k not in data.files]
            if missing:
                raise UniK3DError(f"{npz_path}: missing arrays {', '.join(missing)}")
            arrays = {k: data[k] for k in ARRAY_KEYS}
    except (OSError, ValueError) as exc:
        raise UniK3DError(f"{npz_path}: not a readable .npz ({exc})") from None
    image = load_image(root / f"{sample_id}.png")
    info = _read_json(root / f"{sample_id}.json")
    h, w = arrays["distance"].shape
    if image.shape[:2] != (h, w) or arrays["rays"].shape != (h, w, 3):
        raise UniK3DError(f"{root / sample_id}: image {image.shape[:2]}, rays {arrays['rays'].shape} "
                          f"and distance {(h, w)} disagree")
    layout = info.get("scene", {}).get("layout", "room")
    return {"id": sample_id, "image": image, **arrays, "info": info, "group": info.get("group"),
            "metric_group": info.get("metric_group"), "camera": info.get("camera", {}).get("official"),
            "max_depth": MAX_DEPTH.get(layout, MAX_DEPTH["outdoor"])}


class SynthDataset:
    """Indexable view of a dataset folder; items are `load_sample` dicts (loaded on access)."""

    def __init__(self, root: str | Path, groups: Iterable[str] | None = None):
        self.root = Path(root)
        self.ids = list_samples(self.root, groups)

    def __len__(self) -> int:
        return len(self.ids)

    def __getitem__(self, i: int) -> dict:
        return load_sample(self.root, self.ids[i])
