"""Evaluate checkpoints on a synthetic dataset folder with the paper's metrics.

    python -m training.evaluate --weights W [--weights W2 ...] --data DIR [--csv out.csv]
                             [--plot out.png] [--resolution-level 9] [--max-depth M] [--limit N]
                             [--baseline TRAIN_DIR]

    python -m training.evaluate --weights W [--weights W2 ...] --clips DIR [--csv out.csv]
                             [--voxel 0.05] [--threshold 0.05] [--stabilise off,scale]
                             [--resolution-level 9] [--limit N]

With --data (a sample set of `python -m synth`): prints the paper's table layout (one row per
checkpoint; per group S.FoV / L.FoV / Pano: δ1^SSI, F_A, ρ_A, A.Rel, RMSE), writes one CSV row
per sample and checkpoint (with the horizontal FoV read from the predicted rays, for the camera
checks), and draws the mean angular-error and F1 curves per group into a PNG (with pillow;
matplotlib is not needed).

With --clips (a clip set of `python -m synth clips`): the temporal metrics of training/clips.py
per clip, model and stabilise mode — the per-frame scale error's mean and spread over the clip
(flicker), without and with the add-on's `scale` stabilisation along the ground-truth camera path,
and the fused cloud's accuracy, completeness, Chamfer distance and F-score at --threshold against
the clip's ground-truth scene. A `ground-truth` row (the ground truth fed through the same path)
comes first: it shows what the fusion and its vote lose on their own.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from . import metrics
from .csv_rows import write_rows
from .dataset import SynthDataset
from model.errors import UniK3DError

COLUMNS = ("model", "id", "group", "lens", "layout", "delta1_ssi", "F_A", "rho_A", "abs_rel", "rmse",
           "hfov_gt_deg", "hfov_pred_deg", "hfov_err_pct", "max_depth", "seconds")
TABLE_METRICS = (("delta1_ssi", "δ1SSI"), ("F_A", "F_A"), ("rho_A", "ρ_A"), ("abs_rel", "A.Rel"),
                 ("rmse", "RMSE"))


def central_hfov_deg(rays: np.ndarray, valid: np.ndarray) -> float:
    """Horizontal FoV along the image's middle row: the longitude span atan2(x, z) of the valid
    pixels plus one pixel's step (pixel centres → image edges). 360 for a full panorama."""
    row = rays[rays.shape[0] // 2][valid[rays.shape[0] // 2]].astype(np.float64)
    row = row[np.isfinite(row).all(-1)]
    if len(row) < 2:
        return float("nan")
    lon = np.unwrap(np.arctan2(row[:, 0], row[:, 2]))
    span = abs(lon[-1] - lon[0])
    return float(np.degrees(span * len(lon) / (len(lon) - 1)))


def _metric_mask(sample: Mapping[str, Any], group: str, max_depth: float) -> np.ndarray:
    # The pixels evaluate_sample scores: valid GT range (depth for S.FoV, distance otherwise).
    rng = sample["depth"] if group == "S.FoV" else sample["distance"]
    with np.errstate(invalid="ignore"):
        return sample["mask"] & np.isfinite(rng) & (rng > 0) & (rng <= max_depth) \
            & np.isfinite(sample["rays"]).all(-1)


def evaluate_one(pred: Mapping[str, Any], sample: Mapping[str, Any], max_depth: float) -> tuple[dict, dict]:
    """Metrics row and curves ({"rho": (thresholds, share), "f1": f1 array}) for one prediction."""
    group = sample["metric_group"]
    gt = {"rays": sample["rays"], "distance": sample["distance"], "depth": sample["depth"],
          "mask": sample["mask"]}
    row = metrics.evaluate_sample(pred, gt, group, max_depth)
    mask = _metric_mask(sample, group, max_depth)
    pred_rays = pred["rays"] if "rays" in pred else pred["points"]
    errors = metrics.angular_errors_deg(pred_rays, sample["rays"], mask)
    gt_points = sample["rays"] * sample["distance"][..., None]
    curves = {"rho": metrics.rho_curve(errors, metrics.RHO_MAX_DEG[group]),
              "f1": metrics.f1_curve(pred["points"], gt_points, mask, max_depth)["f1"]}
    seen = np.isfinite(sample["rays"]).all(-1)
    hfov_gt = central_hfov_deg(sample["rays"], seen)
    hfov_pred = central_hfov_deg(np.asarray(pred_rays), seen)
    row.update(hfov_gt_deg=hfov_gt, hfov_pred_deg=hfov_pred,
               hfov_err_pct=100.0 * abs(hfov_pred - hfov_gt) / hfov_gt if hfov_gt > 0 else float("nan"))
    return row, curves


def evaluate(predict: Callable[[Mapping[str, Any]], Mapping[str, Any]], samples: Iterable[Mapping[str, Any]],
             name: str = "model", max_depth: float | None = None,
             progress: Callable[[str], None] | None = None) -> tuple[list[dict], dict]:
    """Run `predict(sample) -> prediction dict` over samples; returns (CSV rows, curves per group)."""
    rows, curves = [], {}
    for k, sample in enumerate(samples):
        t0 = time.perf_counter()
        pred = predict(sample)
        seconds = time.perf_counter() - t0
        depth_cap = max_depth or sample["max_depth"]
        row, curve = evaluate_one(pred, sample, depth_cap)
        info = sample.get("info", {})
        row.update(model=name, id=sample["id"],
                   lens=info.get("camera", {}).get("blender", {}).get("panorama_type", "PERSP"),
                   layout=info.get("scene", {}).get("layout", ""), max_depth=depth_cap, seconds=seconds)
        rows.append(row)
        curves.setdefault(row["group"], []).append(curve)
        if progress:
            progress(f"{name}: {k + 1} {sample['id']} {row['group']} ρ_A {row['rho_A']:.1f} "
                     f"F_A {row['F_A']:.1f} ({seconds:.1f} s)")
    return rows, curves


_DECIMALS = {"delta1_ssi": 1, "F_A": 1, "rho_A": 1, "abs_rel": 3, "rmse": 2}


BLIND_GRID = (120, 160)   # the group-blind mean camera lives on this grid of normalised coordinates


def _resample_rays(rays: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resampling of a ray map (H, W, 3) to `shape` through normalised image
    coordinates (pixel centres), so ray maps of different sizes and aspects can be averaged."""
    h, w = rays.shape[:2]
    rows = np.minimum(((np.arange(shape[0]) + 0.5) * h / shape[0]).astype(int), h - 1)
    cols = np.minimum(((np.arange(shape[1]) + 0.5) * w / shape[1]).astype(int), w - 1)
    return rays[rows[:, None], cols[None, :]]


def _normalised(total: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(total, axis=-1, keepdims=True)
    return np.where(norm > 1e-9, total / np.maximum(norm, 1e-12), [0.0, 0.0, 1.0]).astype(np.float32)


def constant_baseline(train: Iterable[Mapping[str, Any]], per_group: bool = False
                      ) -> Callable[[Mapping[str, Any]], dict]:
    """The "mean camera, mean distance" baseline: one prediction for every image.

    By default it is blind, as a constant is: the per-pixel mean of all training rays in
    normalised image coordinates (renormalised; (0, 0, 1) where no sample has a ray), resampled
    to each test image's size, and the mean of all training GT distances. `per_group=True` is a
    stricter baseline that is told each test image's metric group: the mean rays of that group at
    that image size and the group's mean distance (its panorama rays are then exact)."""
    ray_sum: dict[tuple, np.ndarray] = {}
    dist_sum: dict[str, list[float]] = {}
    for s in train:
        rays = np.nan_to_num(s["rays"].astype(np.float64))
        if per_group:
            key: tuple = (s["metric_group"], s["rays"].shape)
        else:
            key, rays = ("all",), _resample_rays(rays, BLIND_GRID)
        ray_sum[key] = ray_sum.get(key, 0.0) + rays
        d = s["distance"][s["mask"]]
        acc = dist_sum.setdefault(s["metric_group"] if per_group else "all", [0.0, 0.0])
        acc[0] += float(d.sum())
        acc[1] += d.size
    if not ray_sum:
        raise UniK3DError("baseline: the training folder has no samples")
    mean_rays = {key: _normalised(total) for key, total in ray_sum.items()}
    mean_dist = {g: acc[0] / acc[1] for g, acc in dist_sum.items() if acc[1]}

    def predict(sample: Mapping[str, Any]) -> dict:
        shape = sample["rays"].shape
        if per_group:
            key = (sample["metric_group"], shape)
            if key not in mean_rays or key[0] not in mean_dist:
                raise UniK3DError(f"baseline: no training samples of group {key[0]} at {shape[1]}x{shape[0]}")
            rays, dist_value = mean_rays[key], mean_dist[key[0]]
        else:
            rays = _resample_rays(mean_rays[("all",)], shape[:2])   # nearest: still unit rays
            dist_value = mean_dist["all"]
        dist = np.full(rays.shape[:2], dist_value, np.float32)
        points = rays * dist[..., None]
        return {"points": points, "rays": rays, "distance": dist, "depth": points[..., 2]}
    return predict


def _fmt(v: float, width: int, key: str) -> str:
    return f"{v:{width}.{_DECIMALS.get(key, 2)}f}" if math.isfinite(v) else f"{'-':>{width}}"


def format_table(results: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """The paper's layout: one row per model, a column block per group (S.FoV, L.FoV, Pano)."""
    groups = [g for g in metrics.GROUPS if any(g in agg for agg in results.values())]
    name_w = max([5] + [len(n) for n in results])
    cell = 6
    block = len(TABLE_METRICS) * (cell + 1) - 1
    head1 = " " * name_w
    for g in groups:
        n = max(int(agg[g]["n"]) for agg in results.values() if g in agg)
        head1 += " | " + f"{g} (n={n})".center(block)
    head2 = "model".ljust(name_w) + "".join(
        " | " + " ".join(label.rjust(cell) for _, label in TABLE_METRICS) for _ in groups)
    lines = [head1, head2, "-" * len(head2)]
    for name, agg in results.items():
        line = name.ljust(name_w)
        for g in groups:
            vals = agg.get(g, {})
            line += " | " + " ".join(_fmt(float(vals.get(k, float("nan"))), cell, k) for k, _ in TABLE_METRICS)
        lines.append(line)
    lines.append("δ1SSI, F_A, ρ_A in % (higher is better); A.Rel and RMSE (m) lower is better. "
                 "Depth metrics use z-depth for S.FoV, radial distance otherwise.")
    return "\n".join(lines)


def write_csv(path: str | Path, rows: Sequence[Mapping[str, Any]]) -> None:
    write_rows(path, rows, COLUMNS)


# ------------------------------------------------------------------------------ plot (pillow)
_GROUP_RGB = {"S.FoV": (31, 119, 180), "L.FoV": (255, 127, 14), "Pano": (44, 160, 44)}
_PANEL_W, _PANEL_H, _MARGIN = 460, 340, 50


def _panel(draw, x0: int, title: str, xlabel: str, xticks: Sequence[tuple[float, str]]) -> Callable:
    """Axes box with ticks; returns a function mapping (x in 0..1, y in 0..1) to pixels."""
    left, top = x0 + _MARGIN, _MARGIN // 2 + 14
    right, bottom = x0 + _PANEL_W - 10, _PANEL_H - _MARGIN
    draw.rectangle([left, top, right, bottom], outline=(0, 0, 0))
    draw.text((left, 6), title, fill=(0, 0, 0))
    draw.text((left + 4, bottom + 22), xlabel, fill=(0, 0, 0))
    for frac, label in xticks:
        x = left + frac * (right - left)
        draw.line([x, bottom, x, bottom + 4], fill=(0, 0, 0))
        draw.text((x - 8, bottom + 7), label, fill=(0, 0, 0))
    for i in range(6):
        y = bottom - i / 5 * (bottom - top)
        draw.line([left - 4, y, left, y], fill=(0, 0, 0))
        draw.line([left + 1, y, right - 1, y], fill=(225, 225, 225))
        draw.text((left - 30, y - 6), f"{i / 5:.1f}", fill=(0, 0, 0))

    def to_px(x: float, y: float) -> tuple[float, float]:
        return left + x * (right - left), bottom - y * (bottom - top)
    return to_px


def plot_curves(path: str | Path, curves: Mapping[str, Mapping[str, list[dict]]]) -> None:
    """Left: share of rays within an angular error (0.5°..group max, 30° axis). Right: F1 of the
    point clouds over the log-spaced thresholds 1 cm → max depth/20. Mean over each group's
    samples; one line per model and group (later models drawn thinner)."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:  # pragma: no cover - pillow is a dependency
        raise UniK3DError("evaluate: pillow is needed for --plot") from None
    img = Image.new("RGB", (2 * _PANEL_W, _PANEL_H), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    rho_px = _panel(draw, 0, "share of rays within angular error", "angular error (deg)",
                    [(t / 30, str(t)) for t in (0, 5, 10, 15, 20, 25, 30)])
    f1_px = _panel(draw, _PANEL_W, "F1 of the 3D points", "threshold: 1 cm -> max depth/20 (log)",
                   [(t, f"{t:.2f}") for t in (0, 0.25, 0.5, 0.75, 1.0)])
    legend_y = _MARGIN // 2 + 20
    for m, (model_name, groups) in enumerate(curves.items()):
        width = max(1, 3 - m)
        for group, items in groups.items():
            rgb = _GROUP_RGB.get(group, (120, 120, 120))
            if m:
                rgb = tuple(int(c + (255 - c) * min(0.5, 0.25 * m)) for c in rgb)
            th = items[0]["rho"][0]
            rho = np.nanmean(np.stack([c["rho"][1] for c in items]), axis=0)
            f1 = np.nanmean(np.stack([c["f1"] for c in items]), axis=0)
            if np.isfinite(rho).all():
                draw.line([rho_px(t / 30.0, v) for t, v in zip(th, rho)], fill=rgb, width=width)
            if np.isfinite(f1).all():
                draw.line([f1_px(i / (len(f1) - 1), v) for i, v in enumerate(f1)], fill=rgb, width=width)
            x, _ = f1_px(0.02, 0)
            draw.line([x, legend_y + 6, x + 18, legend_y + 6], fill=rgb, width=width)
            draw.text((x + 22, legend_y), f"{model_name} {group} (n={len(items)})", fill=(0, 0, 0))
            legend_y += 14
    img.save(str(path))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights", action="append", default=[],
                        help="checkpoint (repeat to compare several; 'default' = the bundled model)")
    parser.add_argument("--baseline", metavar="TRAIN_DIR",
                        help="add the constant baselines of this training set: 'constant' (mean camera and "
                             "mean distance, the same for every image) and 'per-group' (the same means per "
                             "metric group, told each image's group)")
    parser.add_argument("--data", help="dataset folder (python -m synth)")
    parser.add_argument("--clips", help="clip set folder (python -m synth clips): temporal metrics")
    parser.add_argument("--voxel", type=float, default=0.05, help="--clips: fusion voxel in metres")
    parser.add_argument("--threshold", type=float, default=0.05, help="--clips: F-score distance threshold (m)")
    parser.add_argument("--stabilise", default="off,scale", help="--clips: stabilise modes, comma-separated")
    parser.add_argument("--csv", help="write per-sample metrics here")
    parser.add_argument("--plot", help="write the angular-error and F1 curves here (PNG)")
    parser.add_argument("--resolution-level", type=int, default=9)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--groups", help="only these generator groups, e.g. pinhole,fisheye")
    parser.add_argument("--max-depth", type=float,
                        help="metric depth cap in metres (default: 10 for rooms, 80 outdoors)")
    parser.add_argument("--limit", type=int, help="evaluate only the first N samples")
    parser.add_argument("--quiet", action="store_true", help="no per-sample progress lines")
    args = parser.parse_args(argv)
    try:
        if (args.data is None) == (args.clips is None):
            raise UniK3DError("give one of --data DIR (samples) or --clips DIR (clips)")
        if args.clips is not None:
            return _main_clips(args)
        if not args.weights and not args.baseline:
            raise UniK3DError("give --weights (and/or --baseline TRAIN_DIR)")
        if args.max_depth is not None and not args.max_depth > 0.2:
            raise UniK3DError(f"--max-depth {args.max_depth}: must be more than 0.2 m (F1 thresholds start at 1 cm)")
        groups = [g.strip() for g in args.groups.split(",")] if args.groups else None
        dataset = SynthDataset(args.data, groups)
        count = min(args.limit, len(dataset)) if args.limit else len(dataset)

        def samples() -> Iterable[dict]:  # loaded lazily, once per model (big sets stay out of memory)
            return (dataset[k] for k in range(count))
        results, all_rows, all_curves = {}, [], {}
        log = None if args.quiet else (lambda m: print(m, file=sys.stderr))
        if args.baseline:
            train = SynthDataset(args.baseline, groups)
            for name, per_group in (("constant", False), ("per-group", True)):
                rows, curves = evaluate(constant_baseline(train, per_group), samples(), name, args.max_depth, log)
                results[name] = metrics.aggregate(rows)
                all_rows += rows
                all_curves[name] = curves
        for weights in args.weights:
            import model
            predictor = model.load(None if weights == "default" else weights, device=args.device)
            name = Path(weights).name if weights != "default" else "default"
            if name in results:
                name = f"{name}#{len(results) + 1}"
            def predict(sample, predictor=predictor):
                return predictor.predict(sample["image"], resolution_level=args.resolution_level)
            rows, curves = evaluate(predict, samples(), name, args.max_depth, log)
            results[name] = metrics.aggregate(rows)
            all_rows += rows
            all_curves[name] = curves
        print(f"UniK3D evaluation on {args.data}: {count} samples, resolution level {args.resolution_level}")
        print(format_table(results))
        if args.csv:
            write_csv(args.csv, all_rows)
            print(f"wrote {args.csv}")
        if args.plot:
            plot_curves(args.plot, all_curves)
            print(f"wrote {args.plot}")
    except UniK3DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _main_clips(args) -> int:
    from . import clips as clipset
    for opt in ("baseline", "plot", "groups", "max_depth"):
        if getattr(args, opt) is not None:
            raise UniK3DError(f"--{opt.replace('_', '-')} is for --data sets, not --clips")
    if not args.voxel > 0:
        raise UniK3DError(f"--voxel {args.voxel}: must be more than 0 m")
    if not args.threshold > 0:
        raise UniK3DError(f"--threshold {args.threshold}: must be more than 0 m")
    modes = clipset.check_modes(args.stabilise)
    folders = clipset.list_clips(args.clips)
    if args.limit:
        folders = folders[: args.limit]
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr))
    rows = clipset.evaluate_clips(clipset.ground_truth, folders, "ground-truth", args.voxel, args.threshold,
                                  modes, log)
    names = {"ground-truth"}
    for weights in args.weights:
        import model
        predictor = model.load(None if weights == "default" else weights, device=args.device)
        name = Path(weights).name if weights != "default" else "default"
        if name in names:
            name = f"{name}#{len(names) + 1}"
        names.add(name)

        def predict(sample, predictor=predictor):
            return predictor.predict(sample["image"], resolution_level=args.resolution_level)
        rows += clipset.evaluate_clips(predict, folders, name, args.voxel, args.threshold, modes, log)
    print(f"UniK3D temporal evaluation on {args.clips}: {len(folders)} clips, resolution level "
          f"{args.resolution_level}")
    print(clipset.format_table(rows))
    if args.csv:
        clipset.write_csv(args.csv, rows)
        print(f"wrote {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
