"""One world-space cloud from many frames of a shot: a voxel grid with an agreement filter.
Pure numpy (no bpy).

Accumulation (`VoxelFusion.add`, one frame at a time): every point falls in a voxel of metric
size; per voxel the grid keeps only sums — weight, weighted position, weighted sRGB colour, the
number of frames that put a point there — so memory grows with the part of the set that was seen,
not with the number of frames. A point's weight is 1 / confidence (UniK3D's confidence is an
uncertainty, larger = less reliable; floored at the network's smallest value, e^−8, so an exact
prediction without one counts fully but finitely).

Agreement (`VoxelFusion.vote`, a second pass over the same frames): each voxel's fused point is
projected into every fused frame that looks at it (through a pinhole, or the frame's own rays for
other lenses: `project.py`); the frame's own predicted distance along that ray either agrees with
the point's distance (within a relative tolerance or one voxel, or within the range of the four
neighbouring samples at a depth edge), lies beyond it (every neighbour sees through this place: it
was empty then — a moving thing, or a wrong prediction), or in front of it (occluded: no vote). A
voxel is kept when more frames agree on it than see through it, so a person walking across a
static set leaves no trail, while a place seen by one frame alone (nothing contradicts it) stays,
as does one no frame could vote on.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import AddonError
from ..geometry.sampling import CV_TO_LOCAL
from .project import frame_projector
from .solve_scale import grid_distances, nearest_distance, sample_distance

CONFIDENCE_FLOOR = float(np.exp(-8.0))  # the network clamps its log confidence at −8
_BITS = 21                               # voxel index range per axis: ±2^20 voxels
_HALF = 1 << (_BITS - 1)


def weights_from_confidence(confidence: np.ndarray | None, n: int) -> np.ndarray:
    if confidence is None:
        return np.ones(n)
    c = np.asarray(confidence, np.float64)
    w = 1.0 / np.maximum(c, CONFIDENCE_FLOOR)
    w[~np.isfinite(c)] = 1.0  # no confidence stored for this frame: every point counts the same
    return w


def voxel_keys(index: np.ndarray) -> np.ndarray:
    """One sortable int64 per integer voxel index (N, 3); AddonError outside ±2^20 voxels."""
    if index.size and (index.min() < -_HALF or index.max() >= _HALF):
        raise AddonError("fuse: the shot spans more than 2^21 voxels along an axis; use a larger "
                         "voxel size")
    u = (index + _HALF).astype(np.int64)
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def merge_voxels(keys: np.ndarray, sums: list[np.ndarray], new_keys: np.ndarray,
                 new_sums: list[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Add one frame's per-voxel `new_sums` (sorted unique `new_keys`) into a grid's `sums`
    (sorted unique `keys`): in place where the voxel is there, inserted at its sorted place where
    it is new (no re-sort of the whole grid). Returns the grid's (keys, sums)."""
    at = np.searchsorted(keys, new_keys)
    known = at < len(keys)
    known[known] = keys[at[known]] == new_keys[known]
    hit, fresh = at[known], ~known
    for total, add in zip(sums, new_sums):
        total[hit] += add[known]
    if fresh.any():
        where = at[fresh]
        keys = np.insert(keys, where, new_keys[fresh])
        sums = [np.insert(total, where, add[fresh], axis=0) for total, add in zip(sums, new_sums)]
    return keys, sums


def voxel_index(keys: np.ndarray) -> np.ndarray:
    """The integer voxel indices (N, 3) of `voxel_keys`."""
    mask = (1 << _BITS) - 1
    keys = np.asarray(keys, np.int64)
    return np.stack([(keys >> (2 * _BITS)) & mask, (keys >> _BITS) & mask, keys & mask], 1) - _HALF


@dataclass
class Fused:
    positions: np.ndarray   # (V, 3) float32, world
    srgb: np.ndarray        # (V, 3) uint8
    confidence: np.ndarray  # (V,) float32: weighted mean confidence (n / Σ 1/c)
    views: np.ndarray       # (V,) frames that put a point in the voxel
    agree: np.ndarray       # (V,) frames whose prediction agrees with the point
    disagree: np.ndarray    # (V,) frames that see through it

    @property
    def kept(self) -> np.ndarray:
        # More frames agree than see through it, or no frame could vote on it at all.
        return (self.agree > self.disagree) | ((self.agree == 0) & (self.disagree == 0))


class VoxelFusion:
    """Accumulates frames into voxels of `voxel` metres; see the module docstring."""

    def __init__(self, voxel: float, tolerance: float = 0.03):
        if not voxel > 0:
            raise AddonError(f"fuse: voxel size {voxel} must be more than 0 m")
        self.voxel = float(voxel)
        self.tolerance = float(tolerance)
        # Sums in float32 (enough for millimetres over thousands of frames) and counts in int32:
        # 44 bytes a voxel.
        self.keys = np.zeros(0, np.int64)
        self.w = np.zeros(0, np.float32)
        self.wp = np.zeros((0, 3), np.float32)
        self.wc = np.zeros((0, 3), np.float32)
        self.n = np.zeros(0, np.float32)       # points (for the mean confidence)
        self.views = np.zeros(0, np.int32)
        self.agree = np.zeros(0, np.int32)
        self.disagree = np.zeros(0, np.int32)
        self.frames = 0

    @property
    def size(self) -> int:
        return len(self.keys)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.keys, self.w, self.wp, self.wc, self.n, self.views,
                                      self.agree, self.disagree))

    def add(self, world: np.ndarray, srgb: np.ndarray | None = None,
            confidence: np.ndarray | None = None, valid: np.ndarray | None = None) -> None:
        world = np.asarray(world, np.float64)
        ok = np.isfinite(world).all(axis=1)
        if valid is not None:
            ok &= valid
        world = world[ok]
        if srgb is None:
            col = np.full((len(world), 3), 128.0)
        else:
            col = np.asarray(srgb, np.float64)[ok]
        w = weights_from_confidence(None if confidence is None else np.asarray(confidence)[ok],
                                    len(world))
        keys = voxel_keys(np.floor(world / self.voxel).astype(np.int64))
        uniq, inv = np.unique(keys, return_inverse=True)
        m = len(uniq)

        def per_voxel(values):
            if values.ndim == 1:
                return np.bincount(inv, values, m)
            return np.stack([np.bincount(inv, values[:, k], m) for k in range(values.shape[1])], 1)

        frame = (uniq, per_voxel(w), per_voxel(world * w[:, None]), per_voxel(col * w[:, None]),
                 np.bincount(inv, minlength=m).astype(np.float64))
        self._merge(*frame)
        self.frames += 1

    def _merge(self, keys, w, wp, wc, n) -> None:
        self.keys, (self.w, self.wp, self.wc, self.n, self.views) = merge_voxels(
            self.keys, [self.w, self.wp, self.wc, self.n, self.views], keys,
            [w, wp, wc, n, np.ones(len(keys), np.int32)])

    def points(self) -> np.ndarray:
        return self.wp.astype(np.float64) / self.w[:, None]

    def vote(self, cam_to_world: np.ndarray, local: np.ndarray, rows: np.ndarray,
             cols: np.ndarray, valid: np.ndarray | None = None) -> bool:
        """One frame's votes: `local` its grid of camera-local points (Blender camera axes),
        `cam_to_world` its rigid pose; any lens (`project.frame_projector`). False when the
        frame has too few rays to project into (no votes)."""
        if len(self.agree) != len(self.keys):  # votes start after the last frame is added
            self.agree = np.zeros(len(self.keys), np.int32)
            self.disagree = np.zeros(len(self.keys), np.int32)
        local = np.asarray(local, np.float64)
        project = frame_projector(local, rows, cols)
        if project is None:
            return False
        dist = grid_distances(local, (len(rows), len(cols)), valid)
        m = np.asarray(cam_to_world, np.float64)
        rel = (self.points() - m[:3, 3]) @ m[:3, :3]  # camera-local, Blender axes
        x, y, ahead = project(rel * CV_TO_LOCAL)
        seen = sample_distance(dist, rows, cols, x, y)
        lo, hi = nearest_distance(dist, rows, cols, x, y)
        here = np.linalg.norm(rel, axis=1)
        slack = np.maximum(self.tolerance * here, self.voxel)
        looked = ahead & np.isfinite(seen)
        with np.errstate(invalid="ignore"):
            # Near a depth edge (or along a grazing surface) the point may lie on either side of
            # the frame's neighbouring samples: within their range it agrees, and the frame sees
            # through it only when every neighbour lies beyond it.
            agree = (np.abs(seen - here) <= slack) | ((lo - slack <= here) & (here <= hi + slack))
            through = lo > here + slack
        self.agree += (looked & agree).astype(np.int32)
        self.disagree += (looked & ~agree & through).astype(np.int32)
        return True

    def result(self) -> Fused:
        pos = self.points().astype(np.float32)
        srgb = np.clip(np.rint(self.wc.astype(np.float64) / self.w[:, None]), 0, 255).astype(np.uint8)
        conf = (self.n / self.w).astype(np.float32)
        return Fused(pos, srgb, conf, self.views.copy(), self.agree.copy(), self.disagree.copy())
