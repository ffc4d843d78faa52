"""`python -m model`: a run writes the documented arrays; every bad input gives rc≠0, one stderr
line and no output file. Plus the runner's PLY / atomic-write behaviour with a stand-in predictor."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

Image = pytest.importorskip("PIL.Image", reason="Pillow is not installed here (scripts/setup.sh installs it)")

from model import runner  # noqa: E402
from model.errors import UniK3DError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEYS = {"points", "rays", "depth", "distance", "confidence", "intrinsics", "sh_coeffs", "image", "net_hw",
        "net_rays", "paddings"}


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(cwd),
           "HF_HUB_CACHE": str(cwd / "hf"), "OMP_NUM_THREADS": "2"}
    return subprocess.run([sys.executable, "-m", "model", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def read_ply(path: Path) -> tuple[list[str], np.ndarray]:
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
             ("blue", "u1"), ("confidence", "<f4")]
    return header, np.frombuffer(data[end:], dtype=dtype)


@pytest.fixture(scope="module")
def photo(tmp_path_factory) -> Path:
    rng = np.random.default_rng(3)
    arr = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    path = tmp_path_factory.mktemp("img") / "photo.png"
    Image.fromarray(arr).save(path)
    return path


def test_cli_success_writes_npz_and_ply(tmp_path, photo, fixture_checkpoint):
    out, ply = tmp_path / "pred.npz", tmp_path / "pred.ply"
    r = cli("--weights", str(fixture_checkpoint("vits")), "--image", str(photo),
            "--resolution-level", "0", "--out", str(out), "--ply", str(ply), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with np.load(out) as d:
        pred = {k: d[k] for k in d.files}
    assert set(pred) == KEYS
    assert pred["points"].shape == (48, 64, 3) and pred["depth"].shape == (48, 64)
    assert pred["intrinsics"].shape == (4,) and pred["sh_coeffs"].shape == (15, 3)
    assert np.array_equal(pred["image"], np.asarray(Image.open(photo)))
    assert np.allclose(np.linalg.norm(pred["rays"], axis=-1), 1.0, atol=1e-4)
    assert np.allclose(pred["points"][..., 2], pred["depth"], rtol=1e-5, atol=1e-6)
    header, verts = read_ply(ply)
    assert header[1] == "format binary_little_endian 1.0"
    finite = np.isfinite(pred["points"]).all(-1).reshape(-1)
    assert f"element vertex {finite.sum()}" in header and len(verts) == finite.sum()
    assert np.allclose(verts["z"], pred["points"].reshape(-1, 3)[finite, 2])
    assert np.array_equal(verts["red"], pred["image"].reshape(-1, 3)[finite, 0])
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_file()) == ["pred.npz", "pred.ply"]


def test_cli_camera_conditions_the_rays(tmp_path, photo, fixture_checkpoint):
    fx, cx, cy = 50.0, 32.0, 24.0
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"name": "Pinhole", "params": [fx, fx, cx, cy]}))
    out = tmp_path / "pred.npz"
    r = cli("--weights", str(fixture_checkpoint("vits")), "--image", str(photo), "--camera", str(cam),
            "--resolution-level", "0", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rays = np.load(out)["rays"]
    v, u = np.mgrid[0:48, 0:64] + 0.5
    pin = np.stack([(u - cx) / fx, (v - cy) / fx, np.ones_like(u)], -1)
    pin /= np.linalg.norm(pin, axis=-1, keepdims=True)
    # Not exact: as officially, the camera is scaled by the unrounded resize factor while the
    # image goes to a multiple of 14, and rays are resampled to network size and back. The
    # unconditioned fixture network's rays are nowhere near this camera's.
    err = np.abs(rays[4:-4, 4:-4] - pin[4:-4, 4:-4])
    assert err.max() < 2e-2 and err.mean() < 5e-3


def _bad_inputs(tmp: Path, photo: Path, weights: Path) -> dict[str, list[str]]:
    (tmp / "notes.png").write_text("not an image\n")
    (tmp / "trunc.safetensors").write_bytes(weights.read_bytes()[:4096])
    (tmp / "cam_syntax.json").write_text("{name: Pinhole")
    (tmp / "cam_name.json").write_text(json.dumps({"name": "Orthographic", "params": [1, 1, 1, 1]}))
    (tmp / "cam_count.json").write_text(json.dumps({"name": "MEI", "params": [1, 2, 3]}))
    (tmp / "cam_nan.json").write_text('{"name": "Pinhole", "params": [NaN, 1, 1, 1]}')
    np.save(tmp / "rays_bad.npy", np.zeros((5, 5, 3), np.float32))
    base = ["--weights", str(weights), "--resolution-level", "0"]
    out = ["--out", str(tmp / "out.npz")]
    img = ["--image", str(photo)]
    return {
        "missing image": base + ["--image", str(tmp / "nope.jpg")] + out,
        "image is a folder": base + ["--image", str(tmp)] + out,
        "not an image": base + ["--image", str(tmp / "notes.png")] + out,
        "missing weights": ["--weights", str(tmp / "nope.safetensors")] + img + out,
        "truncated weights": ["--weights", str(tmp / "trunc.safetensors")] + img + out,
        "weights are an image": ["--weights", str(photo)] + img + out,
        "hub id offline": ["--weights", "lpiccinelli/unik3d-vits"] + img + out,
        "camera missing": base + img + ["--camera", str(tmp / "nope.json")] + out,
        "camera syntax": base + img + ["--camera", str(tmp / "cam_syntax.json")] + out,
        "camera name": base + img + ["--camera", str(tmp / "cam_name.json")] + out,
        "camera params": base + img + ["--camera", str(tmp / "cam_count.json")] + out,
        "camera NaN": base + img + ["--camera", str(tmp / "cam_nan.json")] + out,
        "rays shape": base + img + ["--rays", str(tmp / "rays_bad.npy")] + out,
        "level range": ["--weights", str(weights), "--resolution-level", "10"] + img + out,
        "level not int": ["--weights", str(weights), "--resolution-level", "high"] + img + out,
        "device": base + img + ["--device", "tpu"] + out,
        "out folder missing": base + img + ["--out", str(tmp / "no" / "out.npz")],
        "out is a folder": base + img + ["--out", str(tmp)],
        "unknown option": base + img + out + ["--fast"],
        "no out": base + img,
        "out overwrites image": base + img + ["--out", str(photo)],
    }


def test_cli_bad_inputs_one_line_no_output(tmp_path, photo, fixture_checkpoint):
    cases = _bad_inputs(tmp_path, photo, fixture_checkpoint("vits"))
    before = set(tmp_path.iterdir())
    for name, args in cases.items():
        r = cli(*args, cwd=tmp_path)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (name, r.returncode)   # bad input: 2, like every CLI here
        assert len(lines) == 1 and lines[0].startswith("error: "), (name, r.stderr)
        assert "Traceback" not in r.stderr and r.stdout == "", name
        assert set(tmp_path.iterdir()) == before, f"{name}: left {set(tmp_path.iterdir()) - before}"


# ---- the runner with a stand-in predictor (no network needed) ------------------------------

class FakePredictor:
    def __init__(self, fail: bool = False):
        self.fail = fail
        self.calls = []

    def predict(self, image, camera=None, rays=None, resolution_level=9):
        self.calls.append((camera, rays, resolution_level))
        if self.fail:
            raise UniK3DError("network exploded")
        h, w = image.shape[:2]
        points = np.ones((h, w, 3), np.float32)
        points[0, 0] = np.nan
        points[1, 1] = (1.5, -2.0, 3.0)
        return {"points": points, "rays": points / np.sqrt(3), "depth": points[..., 2].copy(),
                "distance": np.ones((h, w), np.float32), "confidence": np.full((h, w), 0.25, np.float32),
                "intrinsics": np.zeros(4, np.float32), "sh_coeffs": np.zeros((15, 3), np.float32),
                "image": image, "net_hw": np.array([h, w])}


def test_runner_ply_skips_non_finite_points(tmp_path):
    image = np.zeros((3, 4, 3), np.uint8)
    image[1, 1] = (9, 8, 7)
    runner.predict_to_files(FakePredictor(), image, tmp_path / "p.npz", ply=tmp_path / "p.ply")
    header, verts = read_ply(tmp_path / "p.ply")
    assert "element vertex 11" in header and len(verts) == 11
    assert np.isfinite(verts["x"]).all()
    one = verts[4]  # pixel (1, 1) is the fifth finite point
    assert (one["x"], one["y"], one["z"]) == (1.5, -2.0, 3.0)
    assert (one["red"], one["green"], one["blue"]) == (9, 8, 7) and one["confidence"] == 0.25


def test_runner_failure_leaves_nothing(tmp_path):
    image = np.zeros((3, 4, 3), np.uint8)
    with pytest.raises(UniK3DError, match="network exploded"):
        runner.predict_to_files(FakePredictor(fail=True), image, tmp_path / "p.npz", ply=tmp_path / "p.ply")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(UniK3DError, match="does not match the image"):
        runner.predict_to_files(FakePredictor(), image, tmp_path / "p.npz",
                                rays=_save(tmp_path / "r.npy", np.zeros((2, 2, 3), np.float32)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.npy"]


def test_runner_refuses_to_overwrite_the_input(tmp_path):
    path = tmp_path / "x.png"
    Image.new("RGB", (4, 3)).save(path)
    with pytest.raises(UniK3DError, match="overwrite the input"):
        runner.predict_to_files(FakePredictor(), path, path)
    assert path.read_bytes()[:4] == b"\x89PNG"


def _save(path: Path, arr: np.ndarray) -> Path:
    np.save(path, arr)
    return path
