"""Per-frame colour and confidence of a shot's grid, beside its PC2 cache (`<tag>.attrs`).

The PC2 cache holds positions only (what the Mesh Cache modifier reads); fusing the shot into one
cloud also needs each vertex's colour and the network's confidence at every frame. They are
appended here frame by frame in fixed-size records, so the file, like the PC2, is valid after
every finished frame and is cut back to the frames done on resume:
    record = n_vertices × 3 uint8 (sRGB of the footage) + n_vertices float16 (confidence)
Confidence is UniK3D's uncertainty (larger = less reliable); a frame stored without one (an old
work file, a network that gives none) records NaN, without colours mid grey.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .grid import Grid


def path_for(pc2_path: str | os.PathLike) -> Path:
    return Path(pc2_path).with_suffix(".attrs")


def record_dtype(n_vertices: int) -> np.dtype:
    return np.dtype([("rgb", "u1", (n_vertices, 3)), ("confidence", "<f2", (n_vertices,))])


def frame_record(grid: Grid, image: np.ndarray | None, confidence: np.ndarray | None) -> np.ndarray:
    rec = np.zeros(1, record_dtype(grid.n_vertices))
    shape = (grid.height, grid.width)
    if image is not None and image.shape[:2] == shape:
        rec["rgb"][0] = grid.take(np.asarray(image, np.uint8)[..., :3])
    else:
        rec["rgb"][0] = 128
    if confidence is not None and confidence.shape[:2] == shape:
        rec["confidence"][0] = grid.take(np.asarray(confidence, np.float32).reshape(shape))
    else:
        rec["confidence"][0] = np.nan
    return rec


def append(path: Path, grid: Grid, image: np.ndarray | None, confidence: np.ndarray | None,
           samples_before: int) -> None:
    """Write frame `samples_before` (0-based), dropping anything after it (a cut-short tail)."""
    size = record_dtype(grid.n_vertices).itemsize
    mode = "r+b" if path.exists() else "wb"
    with open(path, mode) as fh:
        fh.truncate(size * samples_before)
        fh.seek(size * samples_before)
        fh.write(frame_record(grid, image, confidence).tobytes())


def read(path: str | os.PathLike, n_vertices: int) -> np.ndarray | None:
    """The records (samples,) as a read-only memory map, or None when there is no file."""
    path = Path(path)
    if not path.exists():
        return None
    dtype = record_dtype(n_vertices)
    samples = path.stat().st_size // dtype.itemsize
    if samples == 0:
        return np.zeros(0, dtype)
    return np.memmap(path, dtype=dtype, mode="r", shape=(samples,))


def concatenate(parts: list[str | os.PathLike], out: str | os.PathLike, n_vertices: int,
                samples: list[int]) -> bool:
    """Join the chunks' records (`parts`: their PC2 paths, `samples`: frames each holds) into the
    records beside `out` (a PC2 path). A chunk without records, or with fewer than its frames,
    gets NaN-confidence grey records for what it lacks, so the frames stay aligned; False (and no
    file) when no chunk has any."""
    dtype = record_dtype(n_vertices)
    found = [read(path_for(p), n_vertices) for p in parts]
    target = path_for(out)
    if all(f is None for f in found):
        target.unlink(missing_ok=True)
        return False
    blank = np.zeros(1, dtype)
    blank["rgb"] = 128
    blank["confidence"] = np.nan
    tmp = target.with_name(target.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            for records, count in zip(found, samples):
                have = 0 if records is None else min(len(records), count)
                if have:
                    fh.write(np.ascontiguousarray(records[:have]).tobytes())
                for _ in range(count - have):
                    fh.write(blank.tobytes())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return True
