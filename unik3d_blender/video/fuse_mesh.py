"""A mesh of a static set from many frames of a shot: a truncated signed distance field (TSDF) on
a sparse voxel grid, and a surface-nets surface through its zero level. Pure numpy (no bpy).

Accumulation (`SurfaceFusion.add`, one frame at a time): each pixel's ray is walked through a band
of ± `truncation` voxels around its predicted surface point; every voxel centre the band touches
gets the signed distance (the pixel's distance minus the centre's distance from the camera:
positive in front of the surface, negative behind), weighted by the pixel's reliability; the
pixel's colour goes only to the voxels within one voxel of its surface point (further along an
oblique ray the band lies beside another part of the surface). A frame counts once per voxel
(the mean over its pixels that cross it). Walking the rays rather than projecting voxels works
for any lens (pinhole, fisheye, panorama). Only the band is stored, as sorted voxel keys with
sums, so memory grows with the surface that was seen, not with the volume around it nor with the
number of frames.

Carving (`SurfaceFusion.carve`, a second pass like the cloud's vote): every stored voxel is
projected into each frame; a frame that sees well beyond it (further than the band) records it
as free space. A surface seen by one frame and seen through by several — a moving thing — then
averages to free space and leaves no surface, while a static surface is never seen through.
Like the vote, it projects through a pinhole or the frame's own rays (`project.py`), any lens.

Extraction (`SurfaceFusion.mesh`): a cell is the cube between eight neighbouring voxel centres,
all observed; where their signed distances change sign, the cell gets one vertex at the mean of
the zero crossings on its edges, and every voxel edge with a sign change becomes a quad joining
the four cells around it, facing the free (positive) side. The result is watertight where the
set was seen from enough places, and open where it was not.
"""
from __future__ import annotations

import numpy as np

from ..errors import AddonError
from ..geometry.sampling import CV_TO_LOCAL
from .fuse import merge_voxels, voxel_index, voxel_keys, weights_from_confidence
from .project import frame_projector
from .solve_scale import grid_distances, nearest_distance, sample_distance

TRUNCATION = 3.0  # band half-width in voxels: wide enough to absorb a few percent of depth noise
# About 1.2 GB of sums: past this the voxel is too small for the set (a long outdoor shot with a
# centimetre voxel), and a clear refusal beats Blender running out of memory.
MAX_VOXELS = 40_000_000

_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)
# The cube's 12 edges as pairs of corner numbers (corner = 4·i + 2·j + k).
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.abs(_CORNERS[a] - _CORNERS[b]).sum() == 1], np.int64)


class SurfaceFusion:
    """TSDF accumulator with voxels of `voxel` metres; see the module docstring."""

    def __init__(self, voxel: float, truncation: float = TRUNCATION):
        if not voxel > 0:
            raise AddonError(f"fuse mesh: voxel size {voxel} must be more than 0 m")
        self.voxel = float(voxel)
        self.truncation = float(truncation)
        self.keys = np.zeros(0, np.int64)
        self.w = np.zeros(0, np.float32)          # Σ weight
        self.wd = np.zeros(0, np.float32)         # Σ weight · signed distance (m)
        self.cw = np.zeros(0, np.float32)         # Σ colour weight (near the surface point)
        self.wc = np.zeros((0, 3), np.float32)    # Σ colour weight · sRGB
        self.frames = 0

    @property
    def size(self) -> int:
        return len(self.keys)

    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.keys, self.w, self.wd, self.cw, self.wc))

    def add(self, origin: np.ndarray, directions: np.ndarray, distance: np.ndarray,
            srgb: np.ndarray | None = None, confidence: np.ndarray | None = None) -> None:
        """One frame: camera centre `origin` (3,), unit world ray `directions` (N, 3) and the
        predicted `distance` (N,) along each (NaN or ≤ 0: no surface), its sRGB and confidence."""
        origin = np.asarray(origin, np.float64)
        dirs = np.asarray(directions, np.float64)
        dist = np.asarray(distance, np.float64)
        ok = np.isfinite(dist) & (dist > 0) & np.isfinite(dirs).all(axis=1)
        col = np.full((len(dist), 3), 128.0) if srgb is None else np.asarray(srgb, np.float64)
        w = weights_from_confidence(confidence, len(dist))
        dirs, dist, col, w = dirs[ok], dist[ok], col[ok], w[ok]
        band = self.truncation * self.voxel
        # Half-voxel steps along the ray, so no voxel the band crosses is skipped.
        offsets = np.arange(-band, band + 1e-9, 0.5 * self.voxel)
        t = dist[:, None] + offsets[None, :]
        pos = origin + dirs[:, None, :] * t[..., None]
        sample = voxel_keys(np.floor(pos.reshape(-1, 3) / self.voxel).astype(np.int64)).reshape(t.shape)
        # Each voxel is scored once per pixel that crosses it, at its own centre. A straight ray
        # never comes back to a voxel it left, so its repeats are consecutive samples.
        keep = t > 0
        keep[:, 1:] &= (sample[:, 1:] != sample[:, :-1]) | ~keep[:, :-1]
        pix = np.nonzero(keep)[0]
        keys, vox = np.unique(sample[keep], return_inverse=True)
        centre = (voxel_index(keys)[vox] + 0.5) * self.voxel
        sdf = dist[pix] - np.linalg.norm(centre - origin, axis=1)
        sdf = np.clip(sdf, -band, band)
        m = len(keys)
        wp = w[pix]
        wcol = np.where(np.abs(sdf) <= self.voxel, wp, 0.0)
        per = 1.0 / np.bincount(vox, minlength=m)  # one frame, one vote per voxel
        sums = (np.bincount(vox, wp, m) * per, np.bincount(vox, wp * sdf, m) * per,
                np.bincount(vox, wcol, m) * per,
                np.stack([np.bincount(vox, wcol * col[pix, k], m) for k in range(3)], 1) * per[:, None])
        self._merge(keys, *sums)
        self.frames += 1
        if len(self.keys) > MAX_VOXELS:
            raise AddonError(f"fuse mesh: the set needs more than {MAX_VOXELS:,} voxels of "
                             f"{self.voxel:.3g} m after {self.frames} frames; use a larger mesh voxel "
                             "or fuse fewer frames")

    def _merge(self, keys, w, wd, cw, wc) -> None:
        self.keys, (self.w, self.wd, self.cw, self.wc) = merge_voxels(
            self.keys, [self.w, self.wd, self.cw, self.wc], keys, [w, wd, cw, wc])

    def carve(self, cam_to_world: np.ndarray, local: np.ndarray, rows: np.ndarray, cols: np.ndarray,
              valid: np.ndarray | None = None, confidence: np.ndarray | None = None) -> bool:
        """One frame's free space: `local` its grid of camera-local points (Blender camera axes),
        `cam_to_world` its rigid pose. False when it has too few rays to project into."""
        local = np.asarray(local, np.float64)
        project = frame_projector(local, rows, cols) if len(self.keys) else None
        if project is None:
            return False
        shape = (len(rows), len(cols))
        dist = grid_distances(local, shape, valid)
        weight = weights_from_confidence(confidence, dist.size).reshape(shape)
        m = np.asarray(cam_to_world, np.float64)
        centre = (voxel_index(self.keys) + 0.5) * self.voxel
        rel = (centre - m[:3, 3]) @ m[:3, :3]
        x, y, ahead = project(rel * CV_TO_LOCAL)
        near, _ = nearest_distance(dist, rows, cols, x, y)
        band = self.truncation * self.voxel
        with np.errstate(invalid="ignore"):
            # Free only when every neighbouring sample lies beyond the band (not across an edge).
            free = ahead & (near > np.linalg.norm(rel, axis=1) + band)
        w = sample_distance(weight, rows, cols, x[free], y[free])
        w = np.where(np.isfinite(w), w, 1.0)
        self.w[free] += w
        self.wd[free] += w * band
        return True

    def _lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(position in the grid, found) of voxel keys."""
        at = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        found = (self.keys[at] == keys) if len(self.keys) else np.zeros(keys.shape, bool)
        return at, found

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices (V, 3) float32 world, quads (F, 4) int32, vertex sRGB (V, 3) uint8)."""
        empty = (np.zeros((0, 3), np.float32), np.zeros((0, 4), np.int32), np.zeros((0, 3), np.uint8))
        if not len(self.keys):
            return empty
        value = self.wd / np.maximum(self.w, 1e-12)
        index = voxel_index(self.keys)
        corners, found = self._lookup(voxel_keys((index[:, None, :] + _CORNERS[None]).reshape(-1, 3))
                                      .reshape(-1, 8))
        cv = np.where(found, value[corners], np.nan)
        # A cell is meshed where all eight corners were observed and the sign changes.
        active = found.all(axis=1) & (np.nanmin(cv, axis=1) < 0) & (np.nanmax(cv, axis=1) >= 0)
        cells = np.nonzero(active)[0]
        if not len(cells):
            return empty
        va, vb = cv[cells][:, _EDGES[:, 0]], cv[cells][:, _EDGES[:, 1]]
        cross = (va < 0) != (vb < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cross, va / (va - vb), 0.0)
        pa = _CORNERS[_EDGES[:, 0]].astype(np.float64)
        pb = _CORNERS[_EDGES[:, 1]].astype(np.float64)
        where = pa[None] + s[..., None] * (pb - pa)[None]                  # (C, 12, 3) in cells
        local = (where * cross[..., None]).sum(1) / cross.sum(1, keepdims=True)
        verts = ((index[cells] + 0.5 + local) * self.voxel).astype(np.float32)
        # The colour interpolated (trilinearly) at the vertex from its cell's corners.
        tri = np.prod(np.where(_CORNERS[None] == 1, local[:, None, :], 1.0 - local[:, None, :]), axis=2)
        cw = (tri * self.cw[corners[cells]]).sum(1)[:, None]
        wc = (tri[..., None] * self.wc[corners[cells]]).sum(1)
        colour = np.where(cw > 0, wc / np.maximum(cw, 1e-12), 128.0)
        srgb = np.clip(np.rint(colour), 0, 255).astype(np.uint8)
        vertex_of = np.full(len(self.keys), -1, np.int64)
        vertex_of[cells] = np.arange(len(cells))

        quads = []
        for axis in range(3):
            b, c = [a for a in range(3) if a != axis]
            step = np.zeros(3, np.int64)
            step[axis] = 1
            nxt, ok = self._lookup(voxel_keys(index + step))
            flips = ok & ((value < 0) != (value[nxt] < 0))
            p = np.nonzero(flips)[0]
            eb, ec = np.zeros(3, np.int64), np.zeros(3, np.int64)
            eb[b], ec[c] = 1, 1
            ring = [index[p], index[p] - eb, index[p] - eb - ec, index[p] - ec]
            ids = []
            good = np.ones(len(p), bool)
            for corner in ring:
                at, there = self._lookup(voxel_keys(corner))
                vid = np.where(there, vertex_of[at], -1)
                good &= vid >= 0
                ids.append(vid)
            quad = np.stack(ids, 1)[good]
            inside_first = value[p[good]] < 0   # the free side lies beyond the edge's end
            q = verts[quad].astype(np.float64)
            normal = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
            want = np.where(inside_first, 1.0, -1.0)
            wrong = normal[:, axis] * want < 0
            quad[wrong] = quad[wrong][:, ::-1]
            quads.append(quad)
        faces = np.concatenate(quads).astype(np.int32) if quads else np.zeros((0, 4), np.int32)
        return verts, faces, srgb
