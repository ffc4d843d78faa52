"""A shot cache's files checked before they are read: the JSON has the shape `combine` and
`build_from_cache` rely on, the PC2 holds what its header says, its first frame has positions.
A cache written by this add-on always passes; one edited, cut short or made by something else is
refused in one line naming the file, before anything is written or built (no bpy here)."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import AddonError
from . import pc2
from .grid import Grid

# The largest frame grid taken: a shot's grid is a few hundred thousand vertices (the default is
# 300 k); 200 M (a 200-megapixel frame at full resolution) is past any real one, and a grid that
# claims more ([100000, 100000, 1]) would only exhaust memory.
MAX_GRID_VERTICES = 200_000_000


def _ints(value: Any, minimum: int) -> bool:
    return (isinstance(value, list) and len(value) > 0
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= minimum for v in value))


def check_meta(meta: Any, path: str | os.PathLike) -> dict:
    """`meta` (a cache JSON as `shot.load_meta` read it) when it has the shape a shot cache has;
    AddonError otherwise."""
    name = Path(path).name

    def bad(what: str) -> AddonError:
        return AddonError(f"{name}: not a UniK3D shot cache ({what})")

    if not isinstance(meta, dict):
        raise bad(f"its JSON is a {type(meta).__name__}, not an object")
    s = meta.get("settings")
    if not isinstance(s, dict):
        raise bad('no "settings" object')
    frames, timeline = s.get("video_frames"), s.get("timeline")
    if not _ints(frames, 1) or not _ints(timeline, -(2 ** 31)) or len(frames) != len(timeline):
        raise bad('"video_frames" and "timeline" must be lists of as many frame numbers')
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise bad('"video_frames" must rise')
    step = s.get("step")
    if not isinstance(step, int) or isinstance(step, bool) or step < 1:
        raise bad(f'"step" must be a whole number ≥ 1, got {step!r}')
    grid = meta.get("grid")
    if grid is not None:
        if not (_ints(grid, 1) and len(grid) == 3 and grid[0] >= 2 and grid[1] >= 2):
            raise bad(f'"grid" must be [width ≥ 2, height ≥ 2, stride ≥ 1], got {grid!r}'[:200])
        if Grid(*grid).n_vertices > MAX_GRID_VERTICES:
            raise bad(f'its grid {grid[0]}×{grid[1]} (stride {grid[2]}) has more than '
                      f'{MAX_GRID_VERTICES:,} vertices')
    records = meta.get("records", [])
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise bad("its frame records are not objects")
    if records and grid is None:
        raise bad('frames are recorded but there is no "grid"')
    if not isinstance(meta.get("texture", {}), dict):
        raise bad('"texture" must be an object')
    return meta


def check_pc2(path: str | os.PathLike, n_vertices: int, samples: int) -> None:
    """The PC2 beside a cache JSON: `n_vertices` points, at least `samples` frames actually in
    the file (not only in its header), and a first frame with finite positions."""
    path = Path(path)
    if not path.is_file():
        raise AddonError(f"{path.name}: the point cache is missing")
    head = pc2.read_header(path)
    if head["points"] != n_vertices:
        raise AddonError(f"{path.name}: point cache has {head['points']} points, the grid {n_vertices}")
    if head["samples"] < samples:
        raise AddonError(f"{path.name}: point cache holds {head['samples']} frames, its JSON "
                         f"{samples}")
    need = pc2.HEADER_SIZE + samples * n_vertices * 12
    if path.stat().st_size < need:
        raise AddonError(f"{path.name}: point cache is cut short ({path.stat().st_size:,} of "
                         f"{need:,} bytes)")
    if samples:
        first = np.fromfile(path, dtype="<f4", count=n_vertices * 3, offset=pc2.HEADER_SIZE)
        if not np.isfinite(first).any():
            raise AddonError(f"{path.name}: the point cache's first frame has no finite position")


def check_attrs(path: str | os.PathLike, n_vertices: int, samples: int) -> None:
    """A chunk's colours and confidence beside its PC2 (`attrs.py`), when it has them: a record
    for every frame. (A chunk without the file, made before they were kept, is fine: its frames
    get grey and no confidence.)"""
    from .attrs import record_dtype
    path = Path(path)
    if not path.exists():
        return
    have = path.stat().st_size // record_dtype(n_vertices).itemsize
    if have < samples:
        raise AddonError(f"{path.name}: colours for {have} of {samples} frames (the file is cut short); "
                         "run the chunk again to remake it")
