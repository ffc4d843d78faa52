"""PC2 point caches (the format Blender's Mesh Cache modifier reads), written frame by frame.

Layout (little endian): 12 bytes "POINTCACHE2\\0", int32 version (1), int32 point count,
float32 start frame, float32 sample rate (frames between samples), int32 sample count, then
sample count × point count × 3 float32.

The file is valid after every finished frame: a frame's positions are appended and flushed first,
and only then is the sample count in the header raised, so a process killed mid-frame leaves a
cache that still reads as the frames before it (the partial tail is cut off on the next open).

Blender's Mesh Cache modifier in FRAME mode ignores the header's start frame and rate: it reads
sample index `frame_scale · scene_frame − frame_start` (0-based, clamped, interpolated), so
`modifier_timing` gives the settings that put sample 0 on a chosen timeline frame.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from ..errors import AddonError

MAGIC = b"POINTCACHE2\0"
_HEADER = struct.Struct("<12siiffi")
HEADER_SIZE = _HEADER.size  # 32


def read_header(path: str | os.PathLike) -> dict:
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(HEADER_SIZE)
    except OSError as exc:
        raise AddonError(f"{path}: cannot read point cache ({exc.strerror})") from None
    if len(raw) < HEADER_SIZE:
        raise AddonError(f"{path}: not a PC2 point cache (file too short)")
    magic, version, points, start, rate, samples = _HEADER.unpack(raw)
    if magic != MAGIC:
        raise AddonError(f"{path}: not a PC2 point cache")
    return {"version": version, "points": points, "start": start, "rate": rate, "samples": samples}


def read(path: str | os.PathLike, mmap: bool = True) -> tuple[dict, np.ndarray]:
    """(header, samples × points × 3 float32 array) — a read-only memory map by default."""
    head = read_header(path)
    shape = (head["samples"], head["points"], 3)
    if head["samples"] == 0:
        return head, np.zeros(shape, np.float32)
    need = HEADER_SIZE + 12 * head["samples"] * head["points"]
    if os.path.getsize(path) < need:
        raise AddonError(f"{path}: point cache is shorter than its header says")
    if mmap:
        data = np.memmap(path, dtype="<f4", mode="r", offset=HEADER_SIZE, shape=shape)
    else:
        with open(path, "rb") as fh:
            fh.seek(HEADER_SIZE)
            data = np.fromfile(fh, dtype="<f4", count=int(np.prod(shape))).reshape(shape)
    return head, data


class Writer:
    """Append-only PC2 writer. Opens an existing cache to continue it (resume)."""

    def __init__(self, path: str | os.PathLike, points: int, start: float = 1.0, rate: float = 1.0):
        self.path = Path(path)
        self.points = int(points)
        if self.path.exists():
            head = read_header(self.path)
            if head["points"] != self.points:
                raise AddonError(f"{self.path}: point cache has {head['points']} points, the mesh "
                                 f"has {self.points}")
            self.samples = head["samples"]
            self._fh = open(self.path, "r+b")
            # Cut anything past the last complete sample (a write interrupted by a kill).
            self._fh.truncate(HEADER_SIZE + self.samples * self.points * 12)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.samples = 0
            self._fh = open(self.path, "w+b")
            self._fh.write(_HEADER.pack(MAGIC, 1, self.points, float(start), float(rate), 0))
            self._fh.flush()

    def append(self, positions: np.ndarray) -> int:
        """Add one sample (points × 3); returns the new sample count."""
        arr = np.ascontiguousarray(positions, dtype="<f4")
        if arr.shape != (self.points, 3):
            raise AddonError(f"{self.path}: frame has shape {arr.shape}, expected ({self.points}, 3)")
        self._fh.seek(HEADER_SIZE + self.samples * self.points * 12)
        self._fh.write(arr.tobytes())
        self._fh.flush()
        self.samples += 1
        self._fh.seek(28)  # the sample count, last field of the header
        self._fh.write(struct.pack("<i", self.samples))
        self._fh.flush()
        return self.samples

    def truncate(self, samples: int) -> None:
        """Keep only the first `samples` samples."""
        samples = max(0, min(int(samples), self.samples))
        self._fh.seek(28)
        self._fh.write(struct.pack("<i", samples))
        self._fh.flush()
        self._fh.truncate(HEADER_SIZE + samples * self.points * 12)
        self.samples = samples

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._fh = None

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def concatenate(parts: list[str | os.PathLike], out: str | os.PathLike, start: float = 1.0,
                rate: float = 1.0) -> int:
    """Join PC2 files (same point count) into one, in the given order; returns the sample count."""
    heads = [read_header(p) for p in parts]
    if not heads:
        raise AddonError("no point caches to combine")
    points = heads[0]["points"]
    for p, h in zip(parts, heads):
        if h["points"] != points:
            raise AddonError(f"{p}: point cache has {h['points']} points, {parts[0]} has {points}")
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    total = sum(h["samples"] for h in heads)
    try:
        _copy_samples(parts, heads, tmp, points, start, rate, total)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)   # a part cut short, a full disk: no half-written .tmp left
    return total


def _copy_samples(parts, heads, tmp: Path, points: int, start: float, rate: float, total: int) -> None:
    with open(tmp, "wb") as dst:
        dst.write(_HEADER.pack(MAGIC, 1, points, float(start), float(rate), total))
        for p, h in zip(parts, heads):
            with open(p, "rb") as src:
                src.seek(HEADER_SIZE)
                remaining = h["samples"] * points * 12
                while remaining > 0:
                    chunk = src.read(min(remaining, 1 << 24))
                    if not chunk:
                        raise AddonError(f"{p}: point cache is shorter than its header says")
                    dst.write(chunk)
                    remaining -= len(chunk)


def modifier_timing(first_frame: float, step: int) -> tuple[float, float]:
    """(frame_start, frame_scale) of a Mesh Cache modifier so that sample i shows at timeline
    frame first_frame + i·step (measured in bpy 5.0.1: index = scale·frame − frame_start)."""
    step = max(1, int(step))
    return float(first_frame) / step, 1.0 / step
