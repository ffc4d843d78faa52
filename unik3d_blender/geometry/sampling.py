"""Which pixels a grid keeps, and the one change of frame every object needs. Numpy only: the
photo's mesh and cloud (`mesh.py`, `points.py`) and a shot's fixed grid (`video/grid.py`) share
these."""
from __future__ import annotations

import numpy as np

# OpenCV camera frame (x right, y down, z forward) → Blender camera-local (x right, y up, −z forward).
CV_TO_LOCAL = np.array([1.0, -1.0, -1.0], np.float32)


def sample_indices(n: int, step: int) -> np.ndarray:
    """0, step, 2·step, … and always n−1, so the grid reaches the picture's border."""
    idx = np.arange(0, n, max(1, int(step)), dtype=np.int64)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx
