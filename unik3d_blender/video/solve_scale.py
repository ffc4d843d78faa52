"""Metric scale of a camera solve from per-frame metric distances. Pure numpy (no bpy).

A camera solve (Blender's, or any structure-from-motion) is known up to one scale factor. At every
frame where a track has a marker, the solve says how far the track's bundle is from the solved
camera centre, and the depth network says how far the surface is along that marker's pixel ray.
Their ratio is the solve's scale in metres per solve unit; over tracks and frames it should be
one number. Distances along the ray (not z-depth) are compared, so no lens model is needed: the
marker's pixel picks the prediction, whatever the lens and its distortion.

Robust estimate: each track's ratios (over its frames) are reduced to their median first, so a
track followed for 300 frames counts as much as one followed for 10, and a track stuck on a
moving thing cannot pull the answer by being long; the scale is the median over tracks.
The spread is the median absolute deviation of the tracks' log ratios (≈ a relative spread).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import AddonError

# Fewer than this many tracks and the median and its spread mean little (Blender's own solver
# needs 8 tracks shared by its keyframes; a usable solve nearly always has more).
MIN_TRACKS = 5
# The relative spread (median absolute deviation of the tracks' ratios) above which the tracks
# do not agree on one scale. A metric depth network's distance error on static surfaces is a
# few to ~10 % per pixel, and each track's ratio is already a median over its frames, so a
# consistent shot lands well below this; 15 % means the middle half of the tracks scatter by
# more than ±15 % — tracks on moving things, another shot's predictions, or a bad solve — and
# applying one factor would be a guess.
MAX_SPREAD = 0.15
# Neighbouring grid distances further apart than this (relative) straddle a depth edge: the
# marker takes the nearest one instead of a blend of foreground and background.
EDGE_RATIO = 1.1


@dataclass
class ScaleResult:
    factor: float          # metres per solve unit (multiply the solve by it)
    spread: float          # median absolute deviation of the tracks' log ratios (relative)
    tracks: int            # tracks used
    frames: int            # distinct frames used
    markers: int           # (track, frame) pairs used

    def describe(self) -> str:
        return (f"×{self.factor:.4g} (spread ±{100 * self.spread:.1f} % MAD over {self.tracks} "
                f"tracks, {self.markers} markers in {self.frames} frames)")


def grid_distances(positions: np.ndarray, shape: tuple[int, int],
                   valid: np.ndarray | None = None) -> np.ndarray:
    """(gh, gw) distances of one frame's grid positions; NaN where the grid has no point (or
    `valid`, per position, is False)."""
    d = np.linalg.norm(np.asarray(positions, np.float64).reshape(shape + (3,)), axis=-1)
    d[~np.isfinite(d) | (d <= 0)] = np.nan
    if valid is not None:
        d[~np.asarray(valid).reshape(shape)] = np.nan
    return d


def _bracket(coords: np.ndarray, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lower index into `samples` (sorted pixel indices) and the fraction towards the next."""
    x = np.clip(coords, samples[0], samples[-1])
    i = np.clip(np.searchsorted(samples, x, side="right") - 1, 0, max(len(samples) - 2, 0))
    if len(samples) == 1:
        return i, np.zeros_like(x)
    lo, hi = samples[i], samples[i + 1]
    return i, (x - lo) / np.maximum(hi - lo, 1e-12)


def _corners(dist: np.ndarray, rows: np.ndarray, cols: np.ndarray, x: np.ndarray, y: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the four grid distances around each image point (..., 4), their bilinear weights,
    outside the picture) for points x right, y down in pixels from the top-left corner."""
    x = np.asarray(x, np.float64) - 0.5  # pixel centres sit at +0.5
    y = np.asarray(y, np.float64) - 0.5
    outside = (x < -0.5) | (y < -0.5) | (x > cols[-1] + 0.5) | (y > rows[-1] + 0.5)
    r, fr = _bracket(y, rows.astype(np.float64))
    c, fc = _bracket(x, cols.astype(np.float64))
    r1 = np.minimum(r + 1, len(rows) - 1)
    c1 = np.minimum(c + 1, len(cols) - 1)
    quad = np.stack([dist[r, c], dist[r, c1], dist[r1, c], dist[r1, c1]], -1)
    weights = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], -1)
    return quad, weights, outside


def nearest_distance(dist: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                     x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(smallest, largest) of the four grid distances around each image point (x right, y down,
    pixels from the top-left corner), NaN where none is valid or outside the picture: at a depth
    edge the point may belong to either side, so a vote needs the whole range."""
    quad, _, outside = _corners(dist, rows, cols, x, y)
    lo, hi = np.fmin.reduce(quad, -1), np.fmax.reduce(quad, -1)
    lo[outside] = np.nan
    hi[outside] = np.nan
    return lo, hi


def sample_distance(dist: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                    x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Distances at image points (x right, y down, in pixels from the top-left corner) from a
    grid of distances sampled at pixel `rows` × `cols`: bilinear on smooth surfaces, the nearest
    grid point across a depth edge, NaN outside the picture or where no neighbour is valid."""
    quad, weights, outside = _corners(dist, rows, cols, x, y)
    with np.errstate(invalid="ignore"):
        # fmax/fmin skip NaN (and stay quiet where all four are NaN).
        smooth = np.all(np.isfinite(quad), -1) & \
            (np.fmax.reduce(quad, -1) <= EDGE_RATIO * np.fmin.reduce(quad, -1))
    blended = np.sum(np.where(np.isfinite(quad), quad, 0.0) * weights, -1)
    # Nearest valid corner: the one with the largest weight among the finite ones.
    w_valid = np.where(np.isfinite(quad), weights, -1.0)
    pick = np.argmax(w_valid, -1)
    nearest = np.take_along_axis(quad, pick[..., None], -1)[..., 0]
    out = np.where(smooth, blended, nearest)
    out[outside] = np.nan
    return out


def solve_distances(bundles: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance from each observation's solved camera centre to its track's bundle."""
    return np.linalg.norm(np.asarray(bundles, np.float64) - np.asarray(centres, np.float64), axis=-1)


def estimate_scale(track_ids: np.ndarray, frames: np.ndarray, predicted: np.ndarray,
                   solved: np.ndarray, *, what: str = "the solve", min_tracks: int = MIN_TRACKS,
                   max_spread: float = MAX_SPREAD) -> ScaleResult:
    """The robust scale (metres per solve unit) from per-observation predicted (metric) and solved
    distances. AddonError, one line, when too few tracks remain or they disagree."""
    track_ids = np.asarray(track_ids)
    frames = np.asarray(frames)
    predicted = np.asarray(predicted, np.float64)
    solved = np.asarray(solved, np.float64)
    ok = np.isfinite(predicted) & np.isfinite(solved) & (predicted > 0) & (solved > 1e-12)
    if not ok.any():
        raise AddonError(f"{what}: no marker falls on a frame and pixel with a predicted distance")
    logs = np.log(predicted[ok] / solved[ok])
    ids = track_ids[ok]
    order = np.argsort(ids, kind="stable")
    ids, logs = ids[order], logs[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    per_track = np.array([np.median(part) for part in np.split(logs, starts[1:])])
    if len(per_track) < min_tracks:
        raise AddonError(f"{what}: only {len(per_track)} tracks with bundles have markers on "
                         f"frames with predictions; need at least {min_tracks}")
    centre = float(np.median(per_track))
    spread = float(np.median(np.abs(per_track - centre)))
    result = ScaleResult(float(np.exp(centre)), spread, len(per_track),
                         len(np.unique(frames[ok])), int(ok.sum()))
    if spread > max_spread:
        raise AddonError(f"{what}: the tracks disagree on the scale (spread ±{100 * spread:.0f} % "
                         f"MAD over {result.tracks} tracks, limit {100 * max_spread:.0f} %); check "
                         "that the predictions are of this footage and the tracks are on static "
                         "surfaces")
    return result
