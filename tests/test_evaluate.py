"""The evaluation CLI on a small generated set: wiring checked with an oracle and a known
perturbation, then the fixture weights through the whole pipeline (poor numbers, real table)."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Three tiny samples (pinhole, fisheye, pano), rendered in a separate process (bpy and torch
    stay out of each other's way)."""
    pytest.importorskip("bpy")
    out = tmp_path_factory.mktemp("eval_set")
    run = subprocess.run([sys.executable, "-m", "synth", "--out", str(out), "--count", "3",
                          "--seed", "21", "--size", "40x30"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    return out


def _oracle(sample, scale=1.0):
    dist = sample["distance"] * scale
    return {"points": sample["rays"] * dist[..., None], "rays": sample["rays"], "distance": dist,
            "depth": sample["depth"] * scale}


def test_oracle_scores_perfectly_and_scale_error_shows_only_in_metric_terms(dataset):
    from training.dataset import SynthDataset
    from training.evaluate import evaluate
    from training.metrics import aggregate
    samples = list(SynthDataset(dataset))
    rows, curves = evaluate(_oracle, samples, "oracle")
    agg = aggregate(rows)
    assert set(agg) == {"S.FoV", "L.FoV", "Pano", "All"}
    for g in ("S.FoV", "L.FoV", "Pano"):
        assert agg[g]["delta1_ssi"] == pytest.approx(100.0)
        assert agg[g]["F_A"] == pytest.approx(100.0)
        assert agg[g]["rho_A"] == pytest.approx(100.0)
        assert agg[g]["abs_rel"] == pytest.approx(0.0, abs=1e-9)
        assert np.allclose(curves[g][0]["rho"][1], 1.0) and np.allclose(curves[g][0]["f1"], 1.0)
    assert all(abs(r["hfov_err_pct"]) < 1e-6 for r in rows)
    assert [r["group"] for r in rows] == ["S.FoV", "L.FoV", "Pano"]
    # 10 % too far everywhere: scale-invariant δ1 and the rays are untouched, A.Rel is exactly 0.1.
    rows, _ = evaluate(lambda s: _oracle(s, 1.1), samples, "far")
    for r in rows:
        assert r["delta1_ssi"] == pytest.approx(100.0)
        assert r["rho_A"] == pytest.approx(100.0)
        assert r["abs_rel"] == pytest.approx(0.1, rel=1e-4)
        assert r["F_A"] < 100.0


def test_per_group_baseline_is_the_group_training_mean(dataset):
    from training.dataset import SynthDataset
    from training.evaluate import constant_baseline, evaluate
    samples = list(SynthDataset(dataset))
    # One sample per group: its own rays are the mean camera, so ρ_A is perfect, and the distance
    # is that sample's mean distance, whose A.Rel is computed here by hand.
    rows, _ = evaluate(constant_baseline(samples, per_group=True), samples, "per-group")
    for row, s in zip(rows, samples):
        assert row["rho_A"] == pytest.approx(100.0)
        c = s["distance"][s["mask"]].astype(np.float64).mean()
        gt = (s["depth"] if row["group"] == "S.FoV" else s["distance"]).astype(np.float64)
        with np.errstate(invalid="ignore"):
            keep = s["mask"] & (gt > 0) & (gt <= s["max_depth"])
        pred = (s["rays"][..., 2] * c) if row["group"] == "S.FoV" else np.full(gt.shape, c)
        assert row["abs_rel"] == pytest.approx(np.mean(np.abs(gt[keep] - pred[keep]) / gt[keep]), rel=1e-4)


def test_blind_constant_is_one_mean_camera_and_distance_for_every_image(dataset):
    from training.dataset import SynthDataset
    from training.evaluate import constant_baseline
    samples = list(SynthDataset(dataset))
    pinhole, fisheye, pano = samples
    # Trained on one image, the blind constant gives back that image's rays at its own size
    # (the normalised-coordinate grid round trip is exact there) and its mean distance.
    own = constant_baseline([pinhole])(pinhole)
    seen = pinhole["mask"] & np.isfinite(pinhole["rays"]).all(-1)
    assert np.allclose(own["rays"][seen], pinhole["rays"][seen], atol=1e-6)
    assert np.allclose(own["distance"], pinhole["distance"][pinhole["mask"]].astype(np.float64).mean(), rtol=1e-5)
    # Trained on all three, it is blind: the pinhole and fisheye test images (same size, other
    # content and camera) get the same prediction, the distance is the pooled mean of all three,
    # and the panorama's rays are no longer its own.
    predict = constant_baseline(samples)
    a, b = predict(pinhole), predict(fisheye)
    assert np.array_equal(a["rays"], b["rays"]) and np.array_equal(a["distance"], b["distance"])
    pooled = np.concatenate([s["distance"][s["mask"]].astype(np.float64) for s in samples]).mean()
    assert np.allclose(a["distance"], pooled, rtol=1e-5)
    assert np.allclose(np.linalg.norm(a["rays"], axis=-1), 1.0, atol=1e-5)
    p = predict(pano)["rays"]
    assert p.shape == pano["rays"].shape
    ok = np.isfinite(pano["rays"]).all(-1)
    assert np.degrees(np.arccos(np.clip((p[ok] * pano["rays"][ok]).sum(-1), -1, 1))).mean() > 10.0


def test_cli_with_fixture_weights_prints_table_csv_and_plot(dataset, fixture_checkpoint, tmp_path):
    weights = fixture_checkpoint("vits")
    csv_path, plot_path = tmp_path / "eval.csv", tmp_path / "eval.png"
    run = subprocess.run([sys.executable, "-m", "training.evaluate", "--weights", str(weights), "--data", str(dataset),
                          "--baseline", str(dataset), "--csv", str(csv_path), "--plot", str(plot_path),
                          "--resolution-level", "0", "--quiet"],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    print(run.stdout)
    lines = run.stdout.splitlines()
    header = next(line for line in lines if "S.FoV" in line)
    assert "L.FoV" in header and "Pano" in header
    assert any("δ1SSI" in line and "ρ_A" in line and "RMSE" in line for line in lines)
    for name in (weights.name, "constant", "per-group"):
        row = next(line for line in lines if line.startswith(name))
        assert len(row.split("|")) == 4  # name + three group blocks of numbers
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["model"], r["group"]) for r in rows] == [
        (m, g) for m in ("constant", "per-group", weights.name) for g in ("S.FoV", "L.FoV", "Pano")]
    assert all(0.0 <= float(r["rho_A"]) <= 100.0 and float(r["rmse"]) >= 0.0 for r in rows)
    from PIL import Image
    with Image.open(plot_path) as im:
        assert im.size[0] > im.size[1] > 100


def test_cli_bad_input_is_one_line(tmp_path):
    run = subprocess.run([sys.executable, "-m", "training.evaluate", "--weights", "x.safetensors",
                          "--data", str(tmp_path / "missing")], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "dataset folder not found" in run.stderr
