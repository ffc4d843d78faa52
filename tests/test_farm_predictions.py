"""A folder of per-frame predictions read for a shot (unik3d_blender/farm/predictions.py): the
worker's files and other tools' rays + distance files, every problem found from the headers
before anything is built (missing frames named together, wrong shapes, pickled arrays, mixed
sizes), and the frames handed to a shot as the worker would hand them."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from unik3d_blender.errors import AddonError
from unik3d_blender.farm import predictions

H, W = 6, 8


def rays_and_distance(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rays = rng.normal(size=(H, W, 3)) + [0.0, 0.0, 3.0]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    distance = rng.uniform(1.0, 5.0, (H, W))
    distance[0, 0] = np.nan        # a pixel that saw no surface
    return rays.astype(np.float32), distance.astype(np.float32)


def write(folder, n, **arrays) -> None:
    folder.mkdir(exist_ok=True)
    np.savez(folder / f"frame_{n:06d}.npz", **arrays)


def worker_folder(tmp_path, frames=range(1, 5)):
    folder = tmp_path / "p"
    for n in frames:
        rays, dist = rays_and_distance(n)
        write(folder, n, points=rays * dist[..., None], image=np.full((H, W, 3), n, np.uint8),
              confidence=np.ones((H, W), np.float32), intrinsics=np.ones(4, np.float32), frame=np.int64(n))
    return folder


def test_the_workers_files_and_other_tools_files_both_read(tmp_path):
    fs = predictions.scan(worker_folder(tmp_path), [1, 2, 3, 4])
    assert (fs.width, fs.height, fs.frames, fs.record) == (W, H, [1, 2, 3, 4], None)
    assert predictions.available(fs.folder) == [1, 2, 3, 4]
    gt = tmp_path / "gt"
    rays, dist = rays_and_distance(7)
    write(gt, 7, rays=rays, distance=dist)
    frame = predictions.load_frame(predictions.scan(gt, [7]), 7)
    np.testing.assert_allclose(frame["points"][1:, 1:], (rays * dist[..., None])[1:, 1:], rtol=1e-6)
    assert not np.isfinite(frame["points"][0, 0]).any() and int(frame["frame"]) == 7


def test_the_record_of_python_m_model_frames_is_read(tmp_path):
    folder = worker_folder(tmp_path)
    (folder / "predictions.json").write_text(json.dumps({
        "format": "unik3d-frame-predictions", "version": 1, "fps": 25.0, "lock_lens": False,
        "resolution_level": 0, "model": {"weights": "model.safetensors", "demo": True}}))
    fs = predictions.scan(folder, [1, 2])
    assert fs.fps == 25.0 and fs.demo and not fs.lock_lens and "level 0" in fs.model_key()


def _problem(tmp_path, case):
    folder = worker_folder(tmp_path)
    rays, dist = rays_and_distance()
    if case == "missing":
        os.remove(folder / "frame_000002.npz")
        os.remove(folder / "frame_000003.npz")
    elif case == "wrong shape":
        write(folder, 3, rays=rays, distance=dist[:, :5])
    elif case == "pickled":
        np.savez(folder / "frame_000003.npz", rays=rays, distance=dist,
                 meta=np.array([{"evil": 1}], dtype=object))
    elif case == "mixed sizes":
        write(folder, 3, points=np.zeros((H * 2, W * 2, 3), np.float32))
    elif case == "missing key":
        write(folder, 3, rays=rays)
    elif case == "image dtype":
        write(folder, 3, rays=rays, distance=dist, image=np.zeros((H, W, 3), np.float32))
    elif case == "not npz":
        (folder / "frame_000003.npz").write_bytes(b"PK\x03\x04 broken")
    return folder


@pytest.mark.parametrize("case,needle", [
    ("missing", "frames 2-3 are missing (frame_000002.npz …); nothing was built"),
    ("wrong shape", "frame_000003.npz: key 'distance' has shape (6, 5), expected 6×8"),
    ("pickled", "frame_000003.npz: key 'meta' is a pickled (object) array"),
    ("mixed sizes", "frame_000003.npz: frame is 16×12, frame_000001.npz is 8×6"),
    ("missing key", "frame_000003.npz: missing the key 'distance'"),
    ("image dtype", "frame_000003.npz: key 'image' must be uint8"),
    ("not npz", "frame_000003.npz: not a readable prediction .npz"),
])
def test_a_bad_folder_is_named_in_one_line_before_anything_is_read(tmp_path, case, needle):
    folder = _problem(tmp_path, case)
    with pytest.raises(AddonError) as exc:
        predictions.scan(folder, [1, 2, 3, 4])
    assert needle in str(exc.value) and "\n" not in str(exc.value)


def test_values_a_header_cannot_show_are_refused_when_the_frame_is_read(tmp_path):
    rays, dist = rays_and_distance()
    write(tmp_path / "a", 1, rays=rays * 2.0, distance=dist)
    with pytest.raises(AddonError, match="unit vectors"):
        predictions.load_frame(predictions.scan(tmp_path / "a", [1]), 1)
    write(tmp_path / "b", 1, rays=rays, distance=-dist)
    with pytest.raises(AddonError, match="values ≤ 0"):
        predictions.load_frame(predictions.scan(tmp_path / "b", [1]), 1)
    write(tmp_path / "c", 1, rays=rays, distance=dist, frame=np.int64(9))
    with pytest.raises(AddonError, match="holds frame 9, expected 1"):
        predictions.load_frame(predictions.scan(tmp_path / "c", [1]), 1)


def test_the_runner_hands_the_frames_over_as_the_worker_does(tmp_path):
    """The worker's files go in as hard links (a 4K frame is not copied); other files are
    converted to the worker's keys; a 'frame' event follows each."""
    folder = worker_folder(tmp_path, [1, 2])
    rays, dist = rays_and_distance(3)
    write(folder, 3, rays=rays, distance=dist)
    fs = predictions.scan(folder, [1, 2, 3])
    events = []
    reply = predictions.runner(fs)({"frames": [1, 2, 3], "out_dir": str(tmp_path / "work")}, events.append)
    assert reply["ok"] and reply["computed"] == 0 and [e["frame"] for e in events] == [1, 2, 3]
    assert os.path.samefile(tmp_path / "work" / "frame_000001.npz", folder / "frame_000001.npz")
    with np.load(tmp_path / "work" / "frame_000003.npz") as data:
        assert {"points", "frame"} <= set(data.files)
        np.testing.assert_allclose(data["points"][2], (rays * dist[..., None])[2], rtol=1e-6)
    os.remove(tmp_path / "work" / "frame_000001.npz")   # the shot deletes what it ingested...
    assert (folder / "frame_000001.npz").exists()      # ...and the predictions stay
    assert not list((tmp_path / "work").glob("*.tmp*"))
