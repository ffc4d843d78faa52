"""Several reconstructions side by side: where the next one goes so that none overlaps the last.

Pure numpy (no bpy). Each reconstruction is measured along world X from its prediction and the
rig matrix it was placed with; the next one is shifted along X until its measured extent starts
a gap to the right of the one before. Percentiles rather than the extremes, so that a few far
points (sky, a window) do not push the row apart.
"""
from __future__ import annotations

import math

import numpy as np

from .floor import CV_TO_BLENDER

SAMPLES = 50_000          # points measured per reconstruction (a regular subsample)
PERCENTILES = (2.0, 98.0)
GAP_SHARE = 0.1           # the gap between two neighbours: this share of the wider one ...
MIN_GAP = 0.5             # ... and never less than this (metres)


def x_extent(points_cv: np.ndarray, rig_matrix: np.ndarray, scale: float = 1.0) -> tuple[float, float]:
    """(low, high) world X of a reconstruction: the robust range of its points (OpenCV camera
    frame, H×W×3 or N×3) scaled by `scale` about the camera and placed by the rig's 4×4 world
    matrix, widened to hold the camera itself."""
    pts = np.asarray(points_cv)
    flat = pts.reshape(-1, 3)
    step = max(1, int(math.ceil(flat.shape[0] / SAMPLES)))
    sample = np.asarray(flat[::step], np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)]
    m = np.asarray(rig_matrix, np.float64)
    camera_x = float(m[0, 3])
    if sample.size == 0:
        return camera_x, camera_x
    row = (m[0, :3] @ CV_TO_BLENDER) * float(scale)   # world X of a camera-frame point, less the origin
    xs = sample @ row + camera_x
    lo, hi = (float(v) for v in np.percentile(xs, PERCENTILES))
    return min(lo, camera_x), max(hi, camera_x)


def gap(width_a: float, width_b: float) -> float:
    return max(MIN_GAP, GAP_SHARE * max(width_a, width_b, 0.0))


class Row:
    """The row built so far. `shift(extent)` says how far along X the next reconstruction moves
    (0 for the first); `occupy(extent)` records one that stays where it is (it then still pushes
    later ones to its right)."""

    def __init__(self) -> None:
        self.right: float | None = None    # the right edge of everything placed so far
        self.last_width = 0.0

    def shift(self, extent: tuple[float, float]) -> float:
        lo, hi = extent
        width = hi - lo
        dx = 0.0 if self.right is None else self.right + gap(self.last_width, width) - lo
        self.occupy((lo + dx, hi + dx))
        return dx

    def occupy(self, extent: tuple[float, float]) -> None:
        lo, hi = extent
        self.right = hi if self.right is None else max(self.right, hi)
        self.last_width = hi - lo
