"""Several reconstructions side by side: where the next one goes so that none overlaps the last.

Pure numpy (no bpy). Each reconstruction is measured along world X from its geometry as built
(the world X of its vertices and points); the next one is shifted along X until its measured
extent starts a gap to the right of the one before. Percentiles rather than the extremes, so that
a few far points (sky, a window) do not push the row apart.
"""
from __future__ import annotations

import numpy as np

PERCENTILES = (2.0, 98.0)
GAP_SHARE = 0.1           # the gap between two neighbours: this share of the wider one ...
MIN_GAP = 0.5             # ... and never less than this (metres)


def world_x(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """World X of `points` (N×3) given in the frame the 4×4 `matrix` places in the world."""
    m = np.asarray(matrix, np.float64)
    return np.asarray(points, np.float64).reshape(-1, 3) @ m[0, :3] + m[0, 3]


def x_extent(xs: np.ndarray, origin_x: float) -> tuple[float, float]:
    """(low, high): the robust range of a reconstruction's world X values `xs` (its finite ones),
    widened to hold `origin_x` (its camera)."""
    xs = np.asarray(xs, np.float64).reshape(-1)
    xs = xs[np.isfinite(xs)]
    if xs.size == 0:
        return float(origin_x), float(origin_x)
    lo, hi = (float(v) for v in np.percentile(xs, PERCENTILES))
    return min(lo, float(origin_x)), max(hi, float(origin_x))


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
