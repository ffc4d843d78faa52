"""Temporal metrics on a clip set written by `python -m synth clips` (format: docs/DATASET.md,
"Clip sets"). numpy + scipy; neither torch nor bpy is imported here.

Per clip and model (`clip_metrics`, the predictions of every frame given):
  - scale error of frame t: s_t = median over the frame's valid pixels of log(pred distance / GT
    distance); reported as its mean over the clip (`scale_mean`) and its spread, the standard
    deviation over the clip (`flicker`: a set breathing frame to frame);
  - with stabilise `scale`, the frames are first rescaled by the add-on's own maths
    (unik3d_blender/video/stabilise.py: `pair_ratio` between consecutive frames, then `factors`),
    with the clip's ground-truth camera path as the known motion — what Reconstruct Strip does
    along a tracked camera;
  - the fused cloud: each frame's predicted points (the pixels where the ground truth has a
    surface; see below) put in the world with the ground-truth camera path and fused with the
    add-on's `VoxelFusion` (accumulate, then the agreement vote; the voted-out voxels dropped), then
    compared with the clip's ground-truth scene cloud (scene_points.npz): accuracy (fused → GT
    nearest distance, mean and median), completeness (GT → fused), Chamfer (the mean of the two
    means), precision / recall / F-score at a distance threshold.
The fused cloud is made only of the pixels where the ground truth has a surface (not the sky, not
outside a fisheye's image circle): the scene cloud is the surface those pixels saw, and there is
nothing to compare a sky point with (so a model's invented sky is not counted against it).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from model.errors import UniK3DError
from .csv_rows import write_rows
from .dataset import load_sample

FORMAT = "unik3d-synth-clips"
CLIP_FORMAT = "unik3d-synth-clip"
SAMPLE_FORMAT = "unik3d-synth"
MODES = ("off", "scale")
DEFAULT_VOXEL = 0.05
DEFAULT_THRESHOLD = 0.05
COLUMNS = ("model", "clip", "group", "lens", "layout", "frames", "stabilise", "scale_mean", "flicker",
           "acc_mean", "acc_median", "comp_mean", "comp_median", "chamfer", "precision", "recall",
           "fscore", "fused_points", "voxel", "threshold", "seconds")


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UniK3DError(f"{path}: not a readable JSON file ({exc})") from None


def list_clips(root: str | Path) -> list[Path]:
    """The clip folders of a clip set (from its meta.json)."""
    root = Path(root)
    if not root.is_dir():
        raise UniK3DError(f"{root}: clip set folder not found")
    meta_path = root / "meta.json"
    if not meta_path.exists():
        raise UniK3DError(f"{root}: not a clip set (no meta.json; make one with python -m synth clips)")
    fmt = _read_json(meta_path).get("format")
    if fmt == SAMPLE_FORMAT:
        raise UniK3DError(f"{root}: a sample set, not a clip set (evaluate it with --data)")
    if fmt != FORMAT:
        raise UniK3DError(f"{meta_path}: not a {FORMAT} set (format={fmt!r})")
    clips = [root / e["id"] for e in _read_json(meta_path).get("clips", [])]
    if not clips:
        raise UniK3DError(f"{root}: the clip set lists no clips")
    return clips


def load_clip(folder: str | Path) -> dict:
    """One clip: {"id", "group", "metric_group", "layout", "lens", "poses" (T, 4, 4) camera-to-world
    (Blender camera axes), "frames" (list of load_sample dicts, frame 1 first), "scene_points"
    (N, 3), "record" (camera_path.json)}."""
    folder = Path(folder)
    record = _read_json(folder / "camera_path.json")
    if record.get("format") != CLIP_FORMAT:
        raise UniK3DError(f"{folder / 'camera_path.json'}: not a {CLIP_FORMAT} record")
    frames = [load_sample(folder, f["id"]) for f in record["frames"]]
    poses = np.array([f["matrix_world"] for f in record["frames"]], np.float64)
    try:
        with np.load(folder / record.get("scene_points", "scene_points.npz")) as data:
            scene = np.asarray(data["points"], np.float64)
    except (OSError, KeyError, ValueError) as exc:
        raise UniK3DError(f"{folder}: no readable scene_points.npz ({exc})") from None
    return {"id": record["id"], "group": record["group"], "metric_group": record["metric_group"],
            "layout": record.get("layout", ""), "lens": record["camera"]["blender"].get("panorama_type", "PERSP"),
            "poses": poses, "frames": frames, "scene_points": scene, "record": record}


def ground_truth(sample: Mapping[str, Any]) -> dict:
    """The ground truth as a prediction (points NaN where there is no surface)."""
    dist = sample["distance"].astype(np.float32)
    return {"points": sample["rays"] * dist[..., None], "rays": sample["rays"], "distance": dist}


def _valid(pred: Mapping[str, Any], sample: Mapping[str, Any]) -> np.ndarray:
    d = np.linalg.norm(np.asarray(pred["points"], np.float64), axis=-1)
    g = sample["distance"]
    with np.errstate(invalid="ignore"):
        return sample["mask"] & np.isfinite(g) & (g > 0) & np.isfinite(d) & (d > 0)


def scale_errors(preds: Sequence[Mapping[str, Any]], frames: Sequence[Mapping[str, Any]],
                 factors: Sequence[float] | None = None) -> np.ndarray:
    """s_t = median log(pred distance × factor_t / GT distance) per frame (NaN: no valid pixel)."""
    out = []
    for t, (pred, sample) in enumerate(zip(preds, frames)):
        ok = _valid(pred, sample)
        if not ok.any():
            out.append(np.nan)
            continue
        d = np.linalg.norm(np.asarray(pred["points"], np.float64)[ok], axis=-1)
        k = 1.0 if factors is None else float(factors[t])
        out.append(float(np.median(np.log(d * k / sample["distance"][ok]))))
    return np.array(out)


def _grid(sample: Mapping[str, Any]):
    from unik3d_blender.video.grid import Grid, auto_stride
    h, w = sample["distance"].shape
    return Grid(w, h, auto_stride(h, w))


def _local(grid, pred: Mapping[str, Any], sample: Mapping[str, Any]) -> np.ndarray:
    """Grid points of one frame, camera-local Blender axes, zero (no point) off the valid pixels."""
    pts = np.where(_valid(pred, sample)[..., None], np.asarray(pred["points"], np.float32), np.nan)
    return grid.positions(pts).astype(np.float64)


def _confidence(grid, pred: Mapping[str, Any]) -> np.ndarray | None:
    conf = pred.get("confidence")
    return None if conf is None else grid.take(np.asarray(conf, np.float32)).astype(np.float64)


def stabilise_factors(preds: Sequence[Mapping[str, Any]], frames: Sequence[Mapping[str, Any]],
                      poses: np.ndarray) -> np.ndarray:
    """The add-on's `scale` stabilisation factors of a clip, along the known camera path."""
    from unik3d_blender.video import stabilise
    grid = _grid(frames[0])
    locals_ = [_local(grid, p, s) for p, s in zip(preds, frames)]
    confs = [_confidence(grid, p) for p in preds]
    ratios: list = [None]
    for k in range(1, len(preds)):
        ratios.append(stabilise.pair_ratio(locals_[k - 1], locals_[k], grid.rows, grid.cols, confs[k - 1],
                                           confs[k], poses[k - 1], poses[k]))
    return stabilise.factors(ratios)


def fuse(preds: Sequence[Mapping[str, Any]], frames: Sequence[Mapping[str, Any]], poses: np.ndarray,
         voxel: float, factors: Sequence[float] | None = None) -> np.ndarray:
    """The kept points (V, 3) of the frames fused as the add-on's Fuse Shot does (every frame)."""
    from unik3d_blender.video.fuse import VoxelFusion
    grid = _grid(frames[0])
    fusion = VoxelFusion(voxel)
    locals_ = []
    for t, (pred, sample) in enumerate(zip(preds, frames)):
        local = _local(grid, pred, sample) * (1.0 if factors is None else float(factors[t]))
        valid = np.any(local != 0.0, axis=1)
        locals_.append((local, valid))
        pose = poses[t]
        fusion.add(local @ pose[:3, :3].T + pose[:3, 3], grid.take(sample["image"]), _confidence(grid, pred), valid)
    for (local, valid), pose in zip(locals_, poses):
        fusion.vote(pose, local, grid.rows, grid.cols, valid)
    fused = fusion.result()
    return fused.positions[fused.kept].astype(np.float64)


def cloud_metrics(fused: np.ndarray, scene: np.ndarray, threshold: float) -> dict:
    """Accuracy (fused → scene), completeness (scene → fused), Chamfer, precision/recall/F-score."""
    from scipy.spatial import cKDTree
    if not len(fused) or not len(scene):
        nan = float("nan")
        return {"acc_mean": nan, "acc_median": nan, "comp_mean": nan, "comp_median": nan, "chamfer": nan,
                "precision": 0.0, "recall": 0.0, "fscore": 0.0, "fused_points": len(fused)}
    acc = cKDTree(scene).query(fused)[0]
    comp = cKDTree(fused).query(scene)[0]
    p, r = float(np.mean(acc < threshold)), float(np.mean(comp < threshold))
    return {"acc_mean": float(acc.mean()), "acc_median": float(np.median(acc)), "comp_mean": float(comp.mean()),
            "comp_median": float(np.median(comp)), "chamfer": 0.5 * float(acc.mean() + comp.mean()),
            "precision": p, "recall": r, "fscore": 2 * p * r / (p + r) if p + r > 0 else 0.0,
            "fused_points": len(fused)}


def check_modes(text: str | Sequence[str]) -> tuple[str, ...]:
    modes = tuple(m.strip() for m in text.split(",") if m.strip()) if isinstance(text, str) else tuple(text)
    if not modes or any(m not in MODES for m in modes):
        raise UniK3DError(f"--stabilise {','.join(modes) if modes else text!r}: choose from {','.join(MODES)}")
    return modes


def clip_metrics(preds: Sequence[Mapping[str, Any]], clip: Mapping[str, Any], voxel: float = DEFAULT_VOXEL,
                 threshold: float = DEFAULT_THRESHOLD, modes: Sequence[str] = MODES) -> list[dict]:
    """One row per stabilise mode: scale error, flicker and the fused cloud's metrics."""
    if not voxel > 0:
        raise UniK3DError(f"--voxel {voxel}: must be more than 0 m")
    if not threshold > 0:
        raise UniK3DError(f"--threshold {threshold}: must be more than 0 m")
    frames, poses = clip["frames"], clip["poses"]
    if len(preds) != len(frames):
        raise UniK3DError(f"{clip['id']}: {len(preds)} predictions for {len(frames)} frames")
    rows = []
    for mode in check_modes(modes):
        k = stabilise_factors(preds, frames, poses) if mode == "scale" else None
        s = scale_errors(preds, frames, k)
        s = s[np.isfinite(s)]
        row = {"clip": clip["id"], "group": clip["group"], "lens": clip["lens"], "layout": clip["layout"],
               "frames": len(frames), "stabilise": mode,
               "scale_mean": float(s.mean()) if len(s) else float("nan"),
               "flicker": float(s.std()) if len(s) else float("nan"), "voxel": voxel, "threshold": threshold}
        row.update(cloud_metrics(fuse(preds, frames, poses, voxel, k), clip["scene_points"], threshold))
        rows.append(row)
    return rows


def evaluate_clips(predict: Callable[[Mapping[str, Any]], Mapping[str, Any]], clips: Sequence[str | Path],
                   name: str, voxel: float = DEFAULT_VOXEL, threshold: float = DEFAULT_THRESHOLD,
                   modes: Sequence[str] = MODES, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Run `predict(frame sample)` on every frame of every clip; the rows of `clip_metrics`."""
    import time
    rows = []
    for folder in clips:
        clip = load_clip(folder)
        t0 = time.perf_counter()
        preds = [predict(f) for f in clip["frames"]]
        seconds = time.perf_counter() - t0
        for row in clip_metrics(preds, clip, voxel, threshold, modes):
            row.update(model=name, seconds=seconds)
            rows.append(row)
            if progress:
                progress(f"{name}: {clip['id']} {clip['group']} stabilise {row['stabilise']}: flicker "
                         f"{100 * row['flicker']:.2f} %, Chamfer {row['chamfer']:.3f} m, F {row['fscore']:.3f}")
    return rows


TABLE = (("scale_mean", "scale%", 100.0, 2), ("flicker", "flick%", 100.0, 2), ("acc_mean", "acc", 1.0, 3),
         ("comp_mean", "comp", 1.0, 3), ("chamfer", "chamf", 1.0, 3), ("precision", "P", 1.0, 3),
         ("recall", "R", 1.0, 3), ("fscore", "F", 1.0, 3))


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Means over clips, one line per (model, group, stabilise mode)."""
    keys: dict[tuple, list] = {}
    for r in rows:
        keys.setdefault((r["model"], r["group"], r["stabilise"]), []).append(r)
    name_w = max([5] + [len(k[0]) for k in keys])
    head = (f"{'model'.ljust(name_w)} {'group':8} {'stab':5} {'n':>2} "
            + " ".join(label.rjust(7) for _, label, _, _ in TABLE))
    lines = [head, "-" * len(head)]
    for (model, group, mode), items in keys.items():
        cells = []
        for key, _, mul, dec in TABLE:
            v = np.array([float(r[key]) for r in items])
            v = v[np.isfinite(v)]
            cells.append(f"{mul * v.mean():7.{dec}f}" if len(v) else f"{'-':>7}")
        lines.append(f"{model.ljust(name_w)} {group:8} {mode:5} {len(items):2d} " + " ".join(cells))
    voxel, threshold = (rows[0]["voxel"], rows[0]["threshold"]) if rows else ("-", "-")
    lines.append(f"scale% = mean per-frame log scale error ×100, flick% = its std over the clip ×100 (lower is "
                 f"better); acc/comp/chamf in m (fused voxel {voxel} m); P/R/F at {threshold} m.")
    return "\n".join(lines)


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> None:
    write_rows(path, rows, COLUMNS)
