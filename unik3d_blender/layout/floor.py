"""Finding the floor in a prediction and the rig placement that stands it on world Z = 0.

Pure numpy (no bpy), so scripts, benchmarks and tests use it anywhere. Frames as in
docs/ARCHITECTURE.md: points in the OpenCV camera frame (x right, y down, z forward, metres).

A plane is (n, h): unit normal n pointing from the plane towards the camera, and h > 0 the
camera's height above it, so a point p lies on it when n·p + h = 0. The floor is the plane a
robust fit (RANSAC, then least squares on its inliers) finds among the reliable points, with
two preferences: its normal is near the camera's "up" (OpenCV −y) and, of near-parallel planes
with comparable support (a table top above the floor), the lowest one wins.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

UP_CV = np.array([0.0, -1.0, 0.0])          # the camera's "up" in the OpenCV frame
FORWARD_CV = np.array([0.0, 0.0, 1.0])
# OpenCV camera frame → Blender camera-local frame (a Blender camera looks down −Z, +Y up).
CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])
# A floor tilted further than this from the camera's up is not taken for one: with pitch and
# roll up to ±30° the true up is at most ~41° away, while a wall's normal is then ≥ 49° away.
MAX_TILT_DEG = 45.0
# `auto` keeps the floor only with this much of the reliable points on it.
MIN_SUPPORT = 0.02
MIN_INLIERS = 50


@dataclass
class FloorFit:
    """The result of `fit_floor`: `found` says whether a plane was found at all."""
    found: bool
    normal: np.ndarray = field(default_factory=lambda: UP_CV.copy())  # OpenCV frame, towards the camera
    height: float = float("nan")          # camera height above the plane (metres)
    inliers: int = 0
    share: float = 0.0                    # inliers / reliable points considered
    rms: float = float("nan")             # RMS point-to-plane distance of the inliers (metres)
    reason: str = ""                      # why no plane was found / was refused

    @property
    def tilt_deg(self) -> float:
        """Angle between the plane's normal and the camera's up (OpenCV −y)."""
        return math.degrees(math.acos(float(np.clip(np.dot(self.normal, UP_CV), -1.0, 1.0))))

    def enough(self, min_support: float = MIN_SUPPORT) -> bool:
        return bool(self.found and self.share >= min_support and self.inliers >= MIN_INLIERS)

    def as_plane(self) -> list[float]:
        """(nx, ny, nz, h) in the OpenCV camera frame."""
        return [float(v) for v in self.normal] + [float(self.height)]


def reliable_mask(points: np.ndarray, confidence: np.ndarray | None = None, keep: float = 0.7) -> np.ndarray:
    """(H,W) bool: finite points, and where confidence varies, the `keep` share with the lowest
    confidence value (larger confidence = less reliable: it regresses the error)."""
    pts = np.asarray(points, np.float64)
    ok = np.isfinite(pts).all(axis=-1) & (np.linalg.norm(np.nan_to_num(pts), axis=-1) > 1e-6)
    if confidence is not None:
        conf = np.asarray(confidence, np.float64).reshape(ok.shape)
        ok &= np.isfinite(conf)
        values = conf[ok]
        if values.size and np.ptp(values) > 0:
            ok &= conf <= np.quantile(values, keep)
    return ok


def _plane_from(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planes through point triples p (K,3,3): unit normals (K,3) oriented towards the origin
    (the camera) and heights (K,), NaN for degenerate triples."""
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(n, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n = n / norm[:, None]
    h = -np.einsum("ij,ij->i", n, p[:, 0])
    flip = h < 0
    n[flip] *= -1.0
    h[flip] *= -1.0
    bad = norm < 1e-12
    n[bad] = np.nan
    h[bad] = np.nan
    return n, h


def _band(along: np.ndarray, rel: float, abs_tol: float) -> np.ndarray:
    """Each point's inlier band about a plane with normal n, from `along` = |n·p|: what a
    relative depth error `rel` does to its distance from the plane. Moving p along its ray by
    rel·|p| changes n·p + h by rel·(n·p), so the band is rel·|n·p| (= rel·h for a point on the
    plane): the same near the camera and 30 m away, however grazing the ray. A band of rel·|p|
    instead would, on a street seen at grazing angles, take in a kerb 15 cm up at 8 m and tilt
    the plane."""
    return np.maximum(abs_tol, rel * along)


def _terms(pts: np.ndarray, n: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(|n·p|, |n·p + h|) of every point."""
    along = pts @ n
    return np.abs(along), np.abs(along + h)


def _closeness(pts: np.ndarray, n: np.ndarray, h: float, rel_tol: float, abs_tol: float,
               lnorm: np.ndarray, cos_agree: float) -> float:
    """Σ (1 − (residual / band)²) over the points within the band that agree with the plane."""
    along, residual = _terms(pts, n, h)
    r = residual / _band(along, rel_tol, abs_tol)
    near = (r < 1.0) & (np.abs(lnorm @ n) >= cos_agree)
    return float(np.sum(1.0 - r[near] ** 2))


def _refine(pts: np.ndarray, n: np.ndarray, h: float, rel_tol: float, dist: np.ndarray,
            abs_tol: float, lnorm: np.ndarray, cos_agree: float, rounds: int = 10):
    """Least-squares plane (weighted SVD) on the inliers of (n, h), a few rounds. Each round
    fits the closer half of the inliers (least trimmed squares: the surface most of them lie on
    wins over a near-coplanar neighbour inside the band, a kerb or a rug), and the band narrows
    to three times their robust spread in relative depth, so that things standing on the floor
    do not tilt an accurate plane. Returns (n, h, inliers within the final band, that band as
    a relative depth error)."""
    rel = rel_tol
    along, residual = _terms(pts, n, h)
    inl = (residual < _band(along, rel_tol, abs_tol)) & (np.abs(lnorm @ n) >= cos_agree)
    depth_err = residual / np.maximum(along, 1e-9)
    core = inl & (depth_err <= np.median(depth_err[inl])) if inl.any() else inl
    for _ in range(rounds):
        if core.sum() < 3:
            break
        q = pts[core]
        # Far points carry larger absolute errors (the prediction's error grows with distance).
        w = 1.0 / np.maximum(dist[core], 1e-3)
        c = (q * w[:, None]).sum(0) / w.sum()
        _, _, vt = np.linalg.svd((q - c) * np.sqrt(w)[:, None], full_matrices=False)
        m = vt[2]
        if np.dot(m, n) < 0:
            m = -m
        hh = -float(np.dot(m, c))
        if hh <= 0:
            break
        n, h = m, hh
        along, residual = _terms(pts, n, h)
        depth_err = residual / np.maximum(along, 1e-9)
        inl = (residual < _band(along, rel_tol, abs_tol)) & (np.abs(lnorm @ n) >= cos_agree)
        if inl.sum() < 3:
            break
        median = float(np.median(depth_err[inl]))
        rel = min(rel_tol, 3.0 * 1.4826 * median)
        inl &= residual < _band(along, rel, abs_tol)
        settled = inl & (depth_err <= median)
        if np.array_equal(settled, core):
            break   # the same points again: the same plane
        core = settled
    return n, h, inl, rel


def local_normals(grid: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H,W,3) unit surface normals from image neighbours `step` pixels away (central
    differences; columns wrap, right for a panorama and harmless elsewhere), NaN where a
    neighbour is invalid. A plane's inliers must agree with them, so that a plane that merely
    cuts across a wall or a column gets none of its points."""
    hgt, wid = ok.shape
    step = max(1, min(hgt, wid) // 60)
    p = np.where(ok[..., None], grid, np.nan)
    dx = np.roll(p, -step, axis=1) - np.roll(p, step, axis=1)
    dy = np.full_like(p, np.nan)
    dy[step:-step] = p[2 * step:] - p[:-2 * step]
    n = np.cross(dx, dy)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _local_triples(ok: np.ndarray, count: int, rng: np.random.Generator, below: np.ndarray) -> np.ndarray:
    """`count` triples of flat pixel indices, each a random valid pixel (preferably below the
    camera's horizon) and two valid pixels near it in the image: neighbours in the image mostly
    lie on the same surface, so many more triples span one plane than with triples drawn over
    the whole image (a floor may be a small share of the view)."""
    hgt, wid = ok.shape
    seeds = np.flatnonzero(ok & below)
    if len(seeds) < 3:
        seeds = np.flatnonzero(ok)
    win = max(2, min(hgt, wid) // 10)
    first = seeds[rng.integers(0, len(seeds), count * 4)]
    r0, c0 = np.divmod(first, wid)
    out = [first]
    for _ in range(2):
        rr = np.clip(r0 + rng.integers(-win, win + 1, r0.shape), 0, hgt - 1)
        cc = (c0 + rng.integers(-win, win + 1, c0.shape)) % wid   # wraps around a panorama
        out.append(rr * wid + cc)
    tri = np.stack(out, axis=1)
    flat_ok = ok.reshape(-1)
    good = flat_ok[tri].all(axis=1) & (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
    return tri[good][:count]


def fit_floor(points: np.ndarray, confidence: np.ndarray | None = None, *, up: np.ndarray = UP_CV,
              max_tilt_deg: float = MAX_TILT_DEG, rel_tol: float = 0.02, abs_tol: float = 0.005,
              iterations: int = 600, max_points: int = 40000, candidates: int = 8,
              normal_tol_deg: float = 30.0, seed: int = 0) -> FloorFit:
    """The floor plane of an (H,W,3) point grid (OpenCV frame, metres); see the module docstring.

    A point is an inlier when moving it along its ray by a relative depth error of at most
    `rel_tol` (or `abs_tol` metres) puts it on the plane: predicted depth errors grow with
    distance, and at a grazing angle such an error moves a point mostly along the plane
    (`_band`). Deterministic for a given `seed`."""
    grid = np.asarray(points, np.float64)
    if grid.ndim != 3 or grid.shape[-1] != 3:
        raise ValueError(f"points must be H×W×3, got shape {grid.shape}")
    ok = reliable_mask(grid, confidence)
    total = int(ok.sum())
    if total < 3:
        return FloorFit(False, reason="fewer than 3 valid points")
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    cos_max = math.cos(math.radians(max_tilt_deg))
    flat = np.nan_to_num(grid.reshape(-1, 3))
    rng = np.random.default_rng(seed)
    below = (np.nan_to_num(grid) @ up) < 0
    tri = _local_triples(ok, iterations, rng, below)
    if not len(tri):
        return FloorFit(False, reason="too few valid points")
    normals, heights = _plane_from(flat[tri])
    keep = np.isfinite(heights) & (heights > 1e-4) & (normals @ up >= cos_max)
    normals, heights = normals[keep], heights[keep]
    if not len(normals):
        return FloorFit(False, reason=f"no plane within {max_tilt_deg:.0f}° of the camera's up")

    idx = np.flatnonzero(ok.reshape(-1))
    if len(idx) > max_points:
        idx = rng.choice(idx, max_points, replace=False)
    pts = flat[idx]
    dist = np.linalg.norm(pts, axis=1)
    # Points whose own surface is tilted against a candidate cannot be its inliers: zero band.
    lnorm = np.nan_to_num(local_normals(grid, ok).reshape(-1, 3)[idx])
    cos_agree = math.cos(math.radians(normal_tol_deg))
    # Each candidate's closeness (see `_closeness`) orders the refinement: a triple across a kerb
    # gives a plane with more points within the band than the road's own, but closer to fewer.
    counts = np.empty(len(normals), np.float64)
    # float32 and in place: this ranking is most of the fit's time, and needs no more precision.
    pts_t, lnorm_t = pts.T.astype(np.float32), lnorm.T.astype(np.float32)
    for lo in range(0, len(normals), 64):   # (64, N) residuals at a time keeps memory small
        block = normals[lo:lo + 64].astype(np.float32)
        along = block @ pts_t
        band = np.abs(along)
        band *= rel_tol
        np.maximum(band, abs_tol, out=band)
        along += heights[lo:lo + 64, None].astype(np.float32)
        np.abs(along, out=along)
        along /= band
        np.square(along, out=along)
        np.subtract(1.0, along, out=along)
        np.maximum(along, 0.0, out=along)              # 1 − (residual / band)², 0 outside
        along *= np.abs(block @ lnorm_t) >= cos_agree
        counts[lo:lo + 64] = along.sum(axis=1)

    # Refine the strongest distinct candidates (a triple's plane is rough), then score again.
    refined: list[tuple[np.ndarray, float, np.ndarray]] = []
    spreads: list[float] = []
    for visited, i in enumerate(np.argsort(-counts)):
        if len(refined) >= candidates or counts[i] < 3 or visited >= 8 * candidates:
            break
        # The same plane again when it and a refined plane share most of their points: by
        # points, not by height and angle, since a plane tilted by a degree across a kerb and
        # the road's own plane are that close and yet different surfaces.
        near = [(inl, rel) for (n, h, inl), rel in zip(refined, spreads)
                if np.dot(normals[i], n) > 0.95 and abs(heights[i] - h) < 0.3 * h]
        if near:
            along, residual = _terms(pts, normals[i], float(heights[i]))
            agree_i = np.abs(lnorm @ normals[i]) >= cos_agree
            # Its points in the refined plane's own final band: a compromise across a kerb
            # holds two strips there, the road's own plane all of the road.
            if any(((own := (residual < _band(along, rel, abs_tol)) & agree_i) & inl).sum() > 0.8 * (own | inl).sum()
                   for inl, rel in near):
                continue
        n, h, inl, rel = _refine(pts, normals[i], float(heights[i]), rel_tol, dist, abs_tol, lnorm, cos_agree)
        if np.dot(n, up) >= cos_max:
            refined.append((n, h, inl))
            spreads.append(rel)
    if not refined:
        return FloorFit(False, reason=f"the planes found are tilted more than {max_tilt_deg:.0f}° from the camera's up")
    # Scored by how close their points lie, not by how many lie within the band (MSAC), in the
    # band of the tightest plane found: a plane tilted to take in a kerb and the road beside it
    # holds more points within 2 % than the road's own plane, but lies close to fewer of them.
    tight = min(spreads)
    sizes = np.array([_closeness(pts, n, h, tight, abs_tol, lnorm, cos_agree) for n, h, _ in refined])
    counts = np.array([inl.sum() for _, _, inl in refined])
    best = int(np.argmax(sizes))
    nb, hb, _ = refined[best]
    # Of planes nearly parallel to the best with at least a third of its support, the lowest:
    # the floor rather than a large table top or a roof below the camera.
    # A "lower plane" must be another surface: clearly lower and sharing few of the best's points.
    _, _, inl_b = refined[best]
    pick = [k for k, (n, h, inl) in enumerate(refined)
            if k == best or (np.dot(n, nb) > math.cos(math.radians(10.0)) and sizes[k] >= sizes[best] / 3
                             and h > 1.03 * hb and (inl & inl_b).sum() < 0.2 * counts[k])]
    k = max(pick, key=lambda j: refined[j][1])
    n, h, inl = refined[k]
    rms = float(np.sqrt(np.mean((pts[inl] @ n + h) ** 2))) if inl.any() else float("nan")
    # Support is counted in the full band, so that it means the same for exact and noisy points.
    along, residual = _terms(pts, n, h)
    count = int(((residual < _band(along, rel_tol, abs_tol)) & (np.abs(lnorm @ n) >= cos_agree)).sum())
    return FloorFit(True, normal=np.asarray(n, np.float64), height=float(h),
                    inliers=int(round(count * total / len(pts))), share=count / len(pts), rms=rms)


def plane_through(points: np.ndarray) -> FloorFit:
    """The least-squares plane through ≥ 3 given points (OpenCV frame), normal towards the
    camera; ValueError for fewer than 3 points, collinear points or a plane through the camera."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 3:
        raise ValueError(f"a floor needs at least 3 points, got {len(pts)}")
    c = pts.mean(axis=0)
    _, s, vt = np.linalg.svd(pts - c, full_matrices=False)
    span = float(s[0])
    if span <= 1e-9 or s[1] <= 1e-6 * span:
        raise ValueError("the points are collinear (or coincide): they do not define a plane")
    n = vt[2]
    h = -float(np.dot(n, c))
    if h < 0:
        n, h = -n, -h
    extent = float(np.max(np.linalg.norm(pts - c, axis=1)))
    if h <= 1e-6 * max(extent, 1e-9):
        raise ValueError("the plane passes through the camera: choose points on the ground")
    rms = float(np.sqrt(np.mean((pts @ n + h) ** 2)))
    return FloorFit(True, normal=n, height=h, inliers=len(pts), share=1.0, rms=rms)


def world_from_cv(normal: np.ndarray, height: float) -> np.ndarray:
    """4×4: OpenCV camera frame → world, with the plane (normal, height) on world Z = 0 (normal
    +Z), the camera at (0, 0, height) and its view heading along world +Y (the yaw of the level
    rig is kept). `normal` = the camera's up gives the level rig: world = (x, z, −y) + height·Z."""
    z = np.asarray(normal, np.float64)
    z = z / np.linalg.norm(z)
    fwd = FORWARD_CV - np.dot(FORWARD_CV, z) * z
    if np.linalg.norm(fwd) < 1e-3:
        # Looking straight down (or up): the image's top edge points where the view heads.
        fwd = UP_CV - np.dot(UP_CV, z) * z
    y = fwd / np.linalg.norm(fwd)
    x = np.cross(y, z)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z])
    m[:3, 3] = (0.0, 0.0, float(height))
    return m


def rig_matrix(normal: np.ndarray, height: float) -> np.ndarray:
    """4×4 matrix_world of the rig empty (its children hold Blender camera-local geometry)."""
    m = world_from_cv(normal, height)
    m[:3, :3] = m[:3, :3] @ CV_TO_BLENDER
    return m


def level_matrix() -> np.ndarray:
    """The level rig (rotation (90°, 0, 0) at the origin) as a 4×4 matrix."""
    return rig_matrix(UP_CV, 0.0)
