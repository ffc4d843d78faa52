"""Fixed-topology grid for animated geometry. Pure numpy.

Every frame of a shot deforms the same mesh (the Mesh Cache modifier needs a constant vertex
count), so the grid keeps every sampled pixel as a vertex whatever its prediction: a non-finite
point is put at the camera centre, where the discontinuity cut (done per frame in Geometry Nodes)
removes its faces.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.sampling import CV_TO_LOCAL, sample_indices

DEFAULT_MAX_VERTICES = 120_000  # 1.4 MB of cache per frame


def auto_stride(height: int, width: int, max_vertices: int = DEFAULT_MAX_VERTICES) -> int:
    stride = 1
    while len(sample_indices(height, stride)) * len(sample_indices(width, stride)) > max_vertices:
        stride += 1
    return stride


@dataclass(frozen=True)
class Grid:
    width: int
    height: int
    stride: int

    @property
    def rows(self) -> np.ndarray:
        return sample_indices(self.height, self.stride)

    @property
    def cols(self) -> np.ndarray:
        return sample_indices(self.width, self.stride)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.rows), len(self.cols)

    @property
    def n_vertices(self) -> int:
        gh, gw = self.shape
        return gh * gw

    def pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-vertex pixel (row, col), row-major over the grid."""
        r, c = np.meshgrid(self.rows, self.cols, indexing="ij")
        return r.ravel(), c.ravel()

    def triangles(self) -> np.ndarray:
        gh, gw = self.shape
        index = np.arange(gh * gw, dtype=np.int32).reshape(gh, gw)
        a, b = index[:-1, :-1].ravel(), index[:-1, 1:].ravel()
        c, d = index[1:, :-1].ravel(), index[1:, 1:].ravel()
        # (a, c, b) and (b, c, d) wind counter-clockwise seen from the camera.
        return np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)

    def uv(self) -> np.ndarray:
        """Per-vertex UV at the pixel centre (v up: Blender images start at the bottom row)."""
        r, c = self.pixels()
        return np.stack([(c + 0.5) / self.width, 1.0 - (r + 0.5) / self.height], 1).astype(np.float32)

    def take(self, arr: np.ndarray) -> np.ndarray:
        """Sample an (H, W, ...) array at the grid's pixels, flattened to (n, ...)."""
        arr = np.asarray(arr)
        if arr.shape[:2] != (self.height, self.width):
            raise ValueError(f"array is {arr.shape[:2]}, the grid is over {self.height}x{self.width}")
        sub = arr[self.rows[:, None], self.cols[None, :]]
        return sub.reshape((self.n_vertices,) + arr.shape[2:])

    def positions(self, points: np.ndarray) -> np.ndarray:
        """Camera-local vertex positions of one frame; non-finite points at the origin."""
        p = self.take(points).astype(np.float32) * CV_TO_LOCAL
        bad = ~np.isfinite(p).all(axis=1)
        if bad.any():
            p[bad] = 0.0
        return np.ascontiguousarray(p)

    def footprint(self, rays: np.ndarray) -> np.ndarray:
        """Per-vertex point radius per metre of distance: half the diagonal of a grid cell's
        angular size, so that discs of radius distance × footprint cover the picture."""
        rays = np.asarray(rays, np.float32)
        h, w = self.height, self.width
        gx = np.zeros((h, w), np.float32)
        gy = np.zeros((h, w), np.float32)
        if w > 1:
            dx = np.linalg.norm(rays[:, 1:] - rays[:, :-1], axis=-1)
            gx[:, :-1] += dx
            gx[:, 1:] += dx
            gx[:, 1:-1] *= 0.5
        if h > 1:
            dy = np.linalg.norm(rays[1:] - rays[:-1], axis=-1)
            gy[:-1] += dy
            gy[1:] += dy
            gy[1:-1] *= 0.5
        angle = np.sqrt(gx ** 2 + gy ** 2) * 0.5 * self.stride
        out = self.take(np.nan_to_num(angle, nan=0.0, posinf=0.0))
        return np.ascontiguousarray(out, np.float32)
