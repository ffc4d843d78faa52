"""Clips through a moving camera (python -m synth clips) and the temporal metrics of
`python -m training.evaluate --clips`: the per-frame ground truth agrees with the camera path
across frames, the movie is the frames, a clip is fixed by (seed, index), and the metrics give
the known answers for the ground truth and for a known per-frame scale error (tiny renders)."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--count", "2", "--seed", "11", "--frames", "4", "--size", "48x36", "--layout", "room",
        "--threads", "1"]
FACTORS = np.array([1.0, 1.1, 0.9, 1.05])


def _synth(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "synth", "clips", "--out", str(out), *extra],
                          cwd=ROOT, capture_output=True, text=True)


@pytest.fixture(scope="module")
def clip_set(tmp_path_factory):
    """Two room clips of four frames (clip 0 pinhole, clip 1 fisheye), in a separate process."""
    pytest.importorskip("bpy")
    out = tmp_path_factory.mktemp("clips")
    run = _synth(out, *ARGS)
    assert run.returncode == 0, run.stderr[-2000:]
    return out


def _clip(clip_set, index):
    from training.clips import load_clip
    return load_clip(clip_set / f"clip_{index:06d}")


def _to_frame(world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points → OpenCV camera coordinates of the camera at `pose` (camera-to-world)."""
    return ((world - pose[:3, 3]) @ pose[:3, :3]) * [1.0, -1.0, -1.0]


def _reprojection_errors(clip, i, j, pose_j):
    """Frame i's surface points seen from frame j (camera `pose_j`), located in frame j's picture
    through frame j's own GT rays (any lens: the rays are the lens): the pixel whose ray is nearest
    in direction, refined to its pixel cell with the local ray derivatives. Where the cell's four
    GT points are on the object the point is on, returns the point's distance from the plane
    through them (in frame j's camera, the pose used only to carry the point), relative to its
    distance from the camera: zero on a flat surface where frame i and frame j agree."""
    from scipy.spatial import cKDTree
    from synth.clips import world_points
    fi, fj = clip["frames"][i], clip["frames"][j]
    cv = _to_frame(world_points(fi, clip["poses"][i]), pose_j)
    obj = fi["object_index"][fi["mask"]]
    dist = np.linalg.norm(cv, axis=1)
    dirs = cv / dist[:, None]
    rays = fj["rays"].astype(np.float64)
    h, w = rays.shape[:2]
    flat = rays.reshape(-1, 3)
    seen = np.flatnonzero(np.isfinite(flat).all(1))
    _, idx = cKDTree(flat[seen]).query(dirs)
    r, c = np.divmod(seen[idx], w)
    r, c = np.clip(r, 1, h - 2), np.clip(c, 1, w - 2)
    jac = np.stack([rays[r, c + 1] - rays[r, c - 1], rays[r + 1, c] - rays[r - 1, c]], -1) / 2
    uv = np.einsum("nij,nj->ni", np.linalg.pinv(np.nan_to_num(jac)), dirs - rays[r, c])  # least squares
    r = np.clip(r + np.floor(uv[:, 1]).astype(int), 0, h - 2)  # the cell (r..r+1, c..c+1) holding it
    c = np.clip(c + np.floor(uv[:, 0]).astype(int), 0, w - 2)
    pts = rays * fj["distance"][..., None].astype(np.float64)
    quad = np.stack([pts[r, c], pts[r, c + 1], pts[r + 1, c + 1], pts[r + 1, c]], 1)  # (N, 4, 3)
    same = np.stack([fj["object_index"][r + a, c + b] for a, b in ((0, 0), (0, 1), (1, 1), (1, 0))], 1) == obj[:, None]
    normal = np.cross(quad[:, 2] - quad[:, 0], quad[:, 3] - quad[:, 1])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    centre = quad.mean(1)
    flat_quad = np.abs(np.einsum("nkj,nj->nk", quad - centre[:, None], normal)).max(1) < 1e-4 * dist
    ok = same.all(1) & np.isfinite(quad).all((1, 2)) & flat_quad
    assert ok.sum() > 200, ok.sum()
    return np.abs(np.einsum("nj,nj->n", cv - centre, normal))[ok] / dist[ok]


@pytest.mark.parametrize("index", [0, 1], ids=["pinhole", "fisheye"])
def test_frames_agree_through_the_camera_path(clip_set, index):
    """Points of the first frame, put in the world with its pose and seen from the last frame's
    pose, land where the last frame's GT sees the same distance; with the first pose used for
    both (the motion ignored) they do not."""
    clip = _clip(clip_set, index)
    assert clip["group"] == ("pinhole", "fisheye")[index]
    poses = clip["poses"]
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.min() > 0.05 and np.ptp(steps) < 1e-3 * steps.max()  # a dolly, steady
    assert np.allclose(np.array([p[:3, :3].T @ p[:3, :3] for p in poses]), np.eye(3), atol=1e-6)
    err = _reprojection_errors(clip, 0, 3, poses[3])
    assert np.median(err) < 1e-5 and np.mean(err < 1e-4) > 0.95, (np.median(err), np.mean(err < 1e-4))
    wrong = _reprojection_errors(clip, 0, 3, poses[0])
    assert np.median(wrong) > 0.01


def test_camera_path_json_and_meta(clip_set):
    meta = json.loads((clip_set / "meta.json").read_text())
    assert meta["format"] == "unik3d-synth-clips" and meta["count"] == 2
    assert [c["group"] for c in meta["clips"]] == ["pinhole", "fisheye"]
    record = json.loads((clip_set / "clip_000000" / "camera_path.json").read_text())
    assert record["format"] == "unik3d-synth-clip"
    assert [f["frame"] for f in record["frames"]] == [1, 2, 3, 4]
    assert record["camera"]["official"]["name"] == "Pinhole" and record["size"] == [48, 36]
    for f in record["frames"]:  # the per-frame JSON's pose is the path's
        info = json.loads((clip_set / "clip_000000" / f"{f['id']}.json").read_text())
        assert info["pose"]["matrix_world"] == f["matrix_world"] and info["frame"] == f["frame"]


def test_movie_decodes_to_the_png_frames(clip_set):
    av = pytest.importorskip("av")
    from model.images import load_image
    folder = clip_set / "clip_000001"
    with av.open(str(folder / "clip.mkv")) as container:
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 4
    for v, img in enumerate(decoded, start=1):
        np.testing.assert_array_equal(img, load_image(folder / f"{v:06d}.png"))


def test_a_clip_is_fixed_by_seed_and_index(clip_set, tmp_path):
    run = _synth(tmp_path, "--count", "1", *ARGS[2:], "--start", "1")  # clip 1 of the same set alone
    assert run.returncode == 0, run.stderr[-2000:]
    a, b = clip_set / "clip_000001", tmp_path / "clip_000001"
    ra, rb = (json.loads((d / "camera_path.json").read_text()) for d in (a, b))
    assert ra["frames"] == rb["frames"] and ra["camera"] == rb["camera"]
    for v in range(1, 5):
        with np.load(a / f"{v:06d}.npz") as x, np.load(b / f"{v:06d}.npz") as y:
            for key in ("rays", "distance", "object_index"):
                np.testing.assert_array_equal(x[key], y[key])
    with np.load(a / "scene_points.npz") as x, np.load(b / "scene_points.npz") as y:
        np.testing.assert_array_equal(x["points"], y["points"])
    other = _synth(tmp_path / "other", "--count", "1", "--seed", "12", "--frames", "2", "--size", "48x36",
                   "--layout", "room", "--threads", "1")
    assert other.returncode == 0, other.stderr[-2000:]
    ro = json.loads((tmp_path / "other" / "clip_000000" / "camera_path.json").read_text())
    assert ro["frames"][0]["matrix_world"] != json.loads((clip_set / "clip_000000" / "camera_path.json")
                                                         .read_text())["frames"][0]["matrix_world"]


@pytest.mark.parametrize("index", [0, 1], ids=["pinhole", "fisheye"])
def test_ground_truth_scores_perfectly(clip_set, index):
    from training.clips import clip_metrics, ground_truth
    clip = _clip(clip_set, index)
    rows = {r["stabilise"]: r for r in clip_metrics([ground_truth(f) for f in clip["frames"]], clip,
                                                      voxel=0.05, threshold=0.05)}
    off = rows["off"]
    assert abs(off["scale_mean"]) < 1e-6 and off["flicker"] < 1e-6
    # Every fused point is on the scene, and the vote keeps all of it: at a depth edge a frame sees
    # through a voxel only when all four neighbouring samples lie beyond it.
    assert off["precision"] == 1.0 and off["acc_median"] < 1e-4 and off["fused_points"] > 100
    assert off["chamfer"] <= 0.05 / 2 and off["recall"] > 0.99 and off["fscore"] > 0.99
    # Along the path the stabiliser compares the same world points (projected through a pinhole,
    # or through the fisheye's own rays): nothing to correct, nothing moved.
    assert rows["scale"]["flicker"] < 1e-3 and rows["scale"]["fscore"] > 0.97


@pytest.mark.parametrize("index", [0, 1], ids=["pinhole", "fisheye"])
def test_a_known_per_frame_scale_error(clip_set, index):
    """Predictions × (1, 1.1, 0.9, 1.05): the scale errors are their logs, the flicker their std;
    the scale stabiliser takes most of it out along the pinhole clip (the fisheye falls back to
    comparing the same pixels, so less), and the fused cloud gets worse than the GT's."""
    from training.clips import clip_metrics, ground_truth, scale_errors
    clip = _clip(clip_set, index)
    preds = [dict(ground_truth(f), points=ground_truth(f)["points"] * k) for f, k in zip(clip["frames"], FACTORS)]
    np.testing.assert_allclose(scale_errors(preds, clip["frames"]), np.log(FACTORS), atol=1e-6)
    rows = {r["stabilise"]: r for r in clip_metrics(preds, clip, voxel=0.05, threshold=0.05)}
    by_hand = np.sqrt(np.mean((np.log(FACTORS) - np.log(FACTORS).mean()) ** 2))
    assert rows["off"]["flicker"] == pytest.approx(by_hand, abs=1e-6)
    assert rows["off"]["scale_mean"] == pytest.approx(np.log(FACTORS).mean(), abs=1e-6)
    assert rows["scale"]["flicker"] < (0.2 if index == 0 else 0.5) * rows["off"]["flicker"]
    assert rows["off"]["chamfer"] > 0.02 and rows["off"]["fscore"] < 0.9


def _one_error_line(run):
    lines = run.stderr.strip().splitlines()
    return run.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in run.stderr


def test_cli_refuses_bad_input_with_one_line(clip_set, tmp_path):
    samples = tmp_path / "samples"
    samples.mkdir()
    (samples / "meta.json").write_text(json.dumps({"format": "unik3d-synth", "samples": []}))
    cases = [(["--clips", str(tmp_path / "missing")], "not found"),
             (["--clips", str(samples)], "not a clip set"),
             (["--clips", str(tmp_path)], "not a clip set"),
             (["--clips", str(clip_set), "--voxel", "0"], "--voxel"),
             (["--clips", str(clip_set), "--threshold", "-1"], "--threshold"),
             (["--clips", str(clip_set), "--stabilise", "off,wobble"], "--stabilise"),
             (["--clips", str(clip_set), "--data", str(samples)], "one of --data")]
    for args, word in cases:
        run = subprocess.run([sys.executable, "-m", "training.evaluate", *args], cwd=ROOT,
                             capture_output=True, text=True)
        assert _one_error_line(run) and word in run.stderr, (args, run.stderr[-1000:])
    for args, word in ((["--frames", "1"], "--frames"), (["--groups", "pano"], "--groups")):
        run = _synth(tmp_path / "x", "--count", "1", *args)
        assert _one_error_line(run) and word in run.stderr, (args, run.stderr[-1000:])


def test_cli_with_fixture_weights_prints_the_temporal_table(clip_set, fixture_checkpoint, tmp_path):
    weights = fixture_checkpoint("vits")
    csv_path = tmp_path / "clips.csv"
    run = subprocess.run([sys.executable, "-m", "training.evaluate", "--weights", str(weights), "--clips",
                          str(clip_set), "--csv", str(csv_path), "--resolution-level", "0", "--quiet"],
                         cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    print(run.stdout)
    lines = run.stdout.splitlines()
    assert any("flick%" in line and "chamf" in line for line in lines)
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["model"], r["clip"], r["stabilise"]) for r in rows] == [
        (m, c, s) for m in ("ground-truth", weights.name) for c in ("clip_000000", "clip_000001")
        for s in ("off", "scale")]
    gt = [r for r in rows if r["model"] == "ground-truth" and r["stabilise"] == "off"]
    assert all(float(r["flicker"]) < 1e-6 and float(r["fscore"]) > 0.97 for r in gt)
    model_rows = [r for r in rows if r["model"] == weights.name]
    assert all(np.isfinite(float(r["flicker"])) and 0.0 <= float(r["fscore"]) <= 1.0 for r in model_rows)
    table = [line for line in lines if line.startswith(("ground-truth", weights.name))]
    assert len(table) == 8  # one line per model, group and stabilise mode


def _clip_runner(folder: Path):
    """A worker stand-in answering with the clip's own ground truth for every requested frame."""
    import os

    def runner(request, on_event):
        os.makedirs(request["out_dir"], exist_ok=True)
        for i, v in enumerate(request["frames"]):
            with np.load(folder / f"{int(v):06d}.npz") as gt:
                rays, dist = gt["rays"], np.where(gt["mask"], gt["distance"], np.nan)
            points = (np.nan_to_num(rays) * dist[..., None]).astype(np.float32)
            path = os.path.join(request["out_dir"], f"frame_{int(v):06d}.npz")
            np.savez(path + ".tmp.npz", points=points, rays=np.nan_to_num(rays).astype(np.float32),
                     frame=np.int64(v))
            os.replace(path + ".tmp.npz", path)
            on_event({"event": "frame", "frame": int(v), "done": i + 1, "total": len(request["frames"])})
        return {"ok": True}

    return runner


@pytest.mark.parametrize("index", [0, 1], ids=["pinhole", "fisheye"])
def test_the_clip_reconstructs_along_its_camera_path_onto_its_scene(clip_set, tmp_path, index):
    """The add-on's own path on a generated clip: its movie as the plate, a camera keyed from
    camera_path.json as the tracked camera, the clip's ground truth as the network: every frame's
    geometry lands on the clip's ground-truth scene, in world space."""
    bpy = pytest.importorskip("bpy")
    from scipy.spatial import cKDTree
    from synth.clips import keyed_camera
    from unik3d_blender import video as uvideo
    folder = clip_set / f"clip_{index:06d}"
    path = json.loads((folder / "camera_path.json").read_text())
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    keyed_camera(scene, path)
    summary = uvideo.reconstruct_video(str(folder / path["movie"]), None, n_frames=len(path["frames"]),
                                       cache_dir=tmp_path / "c", runner=_clip_runner(folder), scene=scene,
                                       along_camera="Tracked", max_vertices=10**6)
    assert summary["done"] == len(path["frames"])
    with np.load(folder / "scene_points.npz") as s:
        tree = cKDTree(s["points"])
    mesh = summary["objects"]["mesh"]
    for f in path["frames"]:
        scene.frame_set(f["frame"])
        ev = mesh.evaluated_get(bpy.context.evaluated_depsgraph_get())
        co = np.zeros(len(ev.data.vertices) * 3)
        ev.data.vertices.foreach_get("co", co)
        m = np.array(ev.matrix_world)
        world = co.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]
        world = world[np.linalg.norm(world - m[:3, 3], axis=1) > 1e-6]  # pixels without a surface
        near, _ = tree.query(world)
        # Within the scene cloud's own voxel (1 cm): its points are voxel means.
        assert len(world) > 500 and np.percentile(near, 99) < path["scene_voxel"], f["frame"]
