"""Ground-truth scenes for the layout tests and benchmark: synthetic renders (synth/) with steep,
known camera poses, written as prediction files (`rays`, `distance`) plus the truth the floor
fit must recover: the world's up in the OpenCV camera frame and the camera's height."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

# (name, group, layout, fisheye lens or None, pitch°, roll°): every group and layout, pitch and
# roll out to ±30° (pitch > 0 looks up).
CASES = (
    ("room_pinhole", "pinhole", "room", None, -25.0, 20.0),
    ("outdoor_pinhole", "pinhole", "outdoor", None, -12.0, -30.0),
    ("room_fisheye", "fisheye", "room", "FISHEYE_EQUIDISTANT", 30.0, -20.0),
    ("outdoor_fisheye", "fisheye", "outdoor", "FISHEYE_EQUISOLID", -30.0, 25.0),
    ("room_pano", "pano", "room", None, 20.0, -25.0),
    ("outdoor_pano", "pano", "outdoor", None, -30.0, 30.0),
)
SEED = 2027
CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])


def truth_up_cv(info: dict) -> np.ndarray:
    """World +Z in the sample camera's OpenCV frame."""
    rot = np.array(info["pose"]["matrix_world"], np.float64)[:3, :3]
    return CV_TO_BLENDER @ rot.T @ np.array([0.0, 0.0, 1.0])


def render_cases(folder: Path, size=(160, 120), cases=CASES) -> dict[str, tuple[Path, dict]]:
    """Render each case once into `folder` (kept: a second call only reads); returns
    {name: (prediction .npz, sample info)}."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, tuple[Path, dict]] = {}
    todo = [c for c in cases if not (folder / f"{c[0]}.json").exists()]
    if todo:
        from synth.generate import Session
        session = Session(threads=0, work_dir=str(folder))
        for k, (name, group, layout, lens, pitch, roll) in enumerate(todo):
            arrays, info = session.sample(SEED, k, group, size, lens=lens, layout=layout,
                                          tilt=(math.radians(pitch), math.radians(roll)))
            np.savez_compressed(folder / f"{name}.npz", rays=arrays["rays"], distance=arrays["distance"],
                                image=arrays["image"])
            (folder / f"{name}.json").write_text(json.dumps(info))
    for name, *_ in cases:
        out[name] = (folder / f"{name}.npz", json.loads((folder / f"{name}.json").read_text()))
    return out


def wall_prediction(path: Path, width: int = 96, height: int = 72) -> Path:
    """A pinhole looking level at a wall 4 m away with a ball in front of it: no floor in view."""
    fx = 0.6 * width
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(u - width / 2) / fx, (v - height / 2) / fx, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    distance = 4.0 / rays[..., 2]
    # A ball of radius 0.8 m at (0.5, -0.3, 2.5): the nearer hit where the ray meets it.
    c = np.array([0.5, -0.3, 2.5])
    b = rays @ c
    disc = b ** 2 - (c @ c - 0.64)
    hit = disc > 0
    distance = np.where(hit, np.minimum(distance, b - np.sqrt(np.where(hit, disc, 0))), distance)
    np.savez(path, rays=rays.astype(np.float32), distance=distance.astype(np.float32))
    return path


def _box_hits(origin: np.ndarray, dirs: np.ndarray, lo, hi) -> np.ndarray:
    """Distance along `dirs` from `origin` into the box [lo, hi] (inf where the ray misses it)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (np.asarray(lo) - origin) / dirs
        t2 = (np.asarray(hi) - origin) / dirs
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((near <= far) & (near > 1e-9), near, np.inf)


def street_prediction(seed: int = 0, camera_height: float = 1.6, width: int = 320, height: int = 240,
                      hfov_deg: float = 90.0, pitch_deg: float = 20.0, yaw_deg: float = 8.0,
                      kerb: float = 0.15) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """An outdoor street seen from the road, ray-cast exactly (numpy): a road (z = 0) 10 m wide
    between pavements a kerb higher, parked cars, buildings 6–30 m tall on both sides, no sky
    (NaN). A 90° pinhole pitched up 20° sees the ground only in the lower part of the frame, and
    at grazing angles. Returns (rays, distance, world up in the OpenCV camera frame, camera
    height above the road)."""
    rng = np.random.default_rng(seed)
    boxes = []
    for side in (1.0, -1.0):
        one = [((5.0, -5.0, -1.0), (8.0, 400.0, kerb))]                           # pavement
        y = -5.0
        while y < 300.0:                                                           # buildings
            depth, tall = rng.uniform(8.0, 25.0), rng.uniform(6.0, 30.0)
            one.append(((8.0, y, 0.0), (30.0, y + depth, tall)))
            y += depth + rng.uniform(0.0, 4.0)
        y = rng.uniform(3.0, 10.0)
        while y < 120.0:                                                           # parked cars
            one.append(((3.0, y, 0.0), (5.0, y + 4.5, 1.5)))
            y += rng.uniform(6.0, 14.0)
        boxes += [((side * lo[0], lo[1], lo[2]), (side * hi[0], hi[1], hi[2])) if side > 0 else
                  ((-hi[0], lo[1], lo[2]), (-lo[0], hi[1], hi[2])) for lo, hi in one]
    fx = 0.5 * width / math.tan(math.radians(hfov_deg) / 2.0)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(u - width / 2) / fx, (v - height / 2) / fx, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    # OpenCV camera axes in the world (Z up): looking along +Y, pitched up about X, then yawed.
    p, yaw = math.radians(pitch_deg), math.radians(yaw_deg)
    cv_to_world = np.stack([np.array([1.0, 0.0, 0.0]),                     # x: right
                            np.array([0.0, math.sin(p), -math.cos(p)]),        # y: down
                            np.array([0.0, math.cos(p), math.sin(p)])], axis=1)  # z: forward
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    cv_to_world = rz @ cv_to_world
    origin = np.array([-1.0, 0.0, camera_height])
    dirs = rays @ cv_to_world.T
    with np.errstate(divide="ignore", invalid="ignore"):
        road = -origin[2] / dirs[..., 2]
    best = np.where(road > 0, road, np.inf)
    for lo, hi in boxes:
        best = np.minimum(best, _box_hits(origin, dirs, lo, hi))
    distance = np.where(best < 1000.0, best, np.nan)
    up_cv = cv_to_world.T @ np.array([0.0, 0.0, 1.0])
    return rays.astype(np.float32), distance.astype(np.float32), up_cv, float(camera_height)
