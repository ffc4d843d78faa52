"""model.video: frame-exact decoding, per-frame npz streaming, resume, lock lens, bad input.

Clips are generated with PyAV in tmp; frame n (1-based) is painted with red = 20·n so that every
frame is different and its number can be read back from the decoded picture, even after lossy
compression. `FakePredictor` is a deterministic numpy stand-in for the network (its output is a
pure function of the image and of the rays it is given), so equality checks are exact.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

av = pytest.importorskip("av")

from model import video  # noqa: E402
from model.errors import UniK3DError  # noqa: E402
from synth.tracked_shot import frame_image, frame_number, make_clip  # noqa: E402,F401


def pinhole_rays(w: int, h: int, f: float, cx: float | None = None, cy: float | None = None):
    cx = w / 2 if cx is None else cx
    cy = h / 2 if cy is None else cy
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u)], -1)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


class FakePredictor:
    """Deterministic stand-in for `model.load(...)`: same API, output a function of the input.

    Focal length depends on the frame's mean red, so per-frame lens estimates vary (for lock lens);
    distance depends on each pixel's colour, so geometry differs per frame and over the picture.
    """

    def __init__(self) -> None:
        self.calls: list[dict] = []

    def predict(self, image, camera=None, rays=None, resolution_level=9):
        image = np.asarray(image, np.uint8)
        h, w = image.shape[:2]
        self.calls.append({"red": float(image[..., 0].mean()), "rays": rays is not None,
                           "camera": camera is not None})
        f = w * (0.8 + float(image[..., 0].mean()) / 1000.0)
        if rays is None:
            rays = pinhole_rays(w, h, f)
        rays = np.asarray(rays, np.float32)
        distance = (1.0 + image[..., 0] / 100.0 + image[..., 2] / 400.0).astype(np.float32)
        points = rays * distance[..., None]
        hfov = 2 * np.arctan(w / 2 / f)
        return {"points": points, "rays": rays, "depth": points[..., 2].copy(),
                "distance": distance, "confidence": (image[..., 1] / 255.0).astype(np.float32),
                "intrinsics": np.array([hfov, hfov * h / w, w / 2, h / 2], np.float32),
                "sh_coeffs": np.zeros((15, 3), np.float32), "image": image,
                "net_hw": np.array([h, w], np.int64)}


def _request(clip, frames, out_dir, **extra) -> dict:
    req = {"id": 7, "cmd": "predict_frames", "video": str(clip), "frames": list(frames),
           "camera": None, "rays": None, "resolution_level": 0, "out_dir": str(out_dir),
           "lock_lens": False, "lens_samples": 3}
    req.update(extra)
    return req


@pytest.fixture
def clip(tmp_path) -> Path:
    return make_clip(tmp_path / "clip.mkv", n=8)


@pytest.mark.parametrize("codec,suffix", [("ffv1", "mkv"), ("libx264", "mp4"), ("png", "mov")])
def test_decode_is_frame_exact_in_presentation_order(tmp_path, codec, suffix):
    # libx264 reorders frames (B-frames); the N-th picture shown must still be frame N.
    clip = make_clip(tmp_path / f"c.{suffix}", n=9, codec=codec)
    info = video.probe(clip)
    assert (info.n_frames, info.width, info.height) == (9, 64, 48)
    got = [(n, frame_number(img)) for n, img, _ in video.iter_frames(clip, [9, 2, 5, 1])]
    assert got == [(1, 1), (2, 2), (5, 5), (9, 9)]


def test_predict_frames_writes_one_exact_npz_per_frame(clip, tmp_path):
    events = []
    pred = FakePredictor()
    reply = video.predict_frames(pred, _request(clip, [3, 4, 5, 6], tmp_path / "out"), events.append)
    assert reply["ok"] is True and reply["id"] == 7 and reply["computed"] == 4
    frames = [e for e in events if e["event"] == "frame"]
    assert [e["frame"] for e in frames] == [3, 4, 5, 6]
    assert [e["done"] for e in frames] == [1, 2, 3, 4] and {e["total"] for e in frames} == {4}
    assert all(e["id"] == 7 and e["infer_s"] >= 0 and e["decode_s"] >= 0 for e in frames)
    for n in (3, 4, 5, 6):
        with np.load(tmp_path / "out" / f"frame_{n:06d}.npz") as data:
            assert int(data["frame"]) == n
            assert frame_number(data["image"]) == n
            # Exactly the model's output for that video frame.
            expect = FakePredictor().predict(frame_image(n))
            np.testing.assert_array_equal(data["points"], expect["points"])
            assert set(expect) | {"frame"} == set(data.files)
    assert not list((tmp_path / "out").glob("*.tmp*"))


def test_resume_skips_finished_frames_and_matches_a_full_run(clip, tmp_path):
    out = tmp_path / "out"
    video.predict_frames(FakePredictor(), _request(clip, [1, 2, 3], out), lambda e: None)
    stamp = (out / "frame_000002.npz").stat().st_mtime_ns
    # A killed writer can leave a temporary file; it must not count as a frame.
    (out / "frame_000004.npz.tmp999").write_bytes(b"partial")
    pred = FakePredictor()
    events = []
    reply = video.predict_frames(pred, _request(clip, [1, 2, 3, 4, 5, 6], out), events.append)
    assert reply["computed"] == 3 and reply["skipped"] == 3
    assert [round(c["red"] / 20) for c in pred.calls] == [4, 5, 6]
    assert [e["done"] for e in events if e["event"] == "frame"] == [4, 5, 6]
    assert (out / "frame_000002.npz").stat().st_mtime_ns == stamp
    assert not (out / "frame_000004.npz.tmp999").exists()
    full = tmp_path / "full"
    video.predict_frames(FakePredictor(), _request(clip, range(1, 7), full), lambda e: None)
    for n in range(1, 7):
        with np.load(out / f"frame_{n:06d}.npz") as a, np.load(full / f"frame_{n:06d}.npz") as b:
            np.testing.assert_array_equal(a["points"], b["points"])


def test_lock_lens_conditions_every_frame_on_the_median_rays(clip, tmp_path):
    pred = FakePredictor()
    events = []
    reply = video.predict_frames(pred, _request(clip, range(1, 9), tmp_path / "o", lock_lens=True,
                                                lens_samples=3), events.append)
    lens = reply["lens"]
    assert lens["sample_frames"] == [1, 5, 8]  # spread over the range, ends included
    # The fake focal length grows with the frame number, so the estimates do vary.
    assert lens["hfov_deg_range"] > 1.0 and lens["ray_deviation_deg_max"] > 0.0
    assert np.argsort(lens["hfov_deg"]).tolist() == [2, 1, 0]
    # The 3 unconditioned samples, then 8 frames all given the same rays.
    assert [c["rays"] for c in pred.calls] == [False] * 3 + [True] * 8
    expect = pinhole_rays(64, 48, 64 * (0.8 + 100 / 1000.0))  # the median sample is frame 5
    rays = []
    for n in range(1, 9):
        with np.load(tmp_path / "o" / f"frame_{n:06d}.npz") as data:
            rays.append(data["rays"])
    for r in rays:
        np.testing.assert_array_equal(r, rays[0])
    np.testing.assert_allclose(rays[0], expect, atol=1e-6)
    assert any(e.get("stage") == "lens" for e in events)


def test_lock_lens_is_shared_by_chunks_and_by_resume(clip, tmp_path):
    out = tmp_path / "o"
    shot = list(range(1, 9))
    a = video.predict_frames(FakePredictor(), _request(clip, [1, 2, 3, 4], out, lock_lens=True,
                                                       lens_frames=shot), lambda e: None)
    pred = FakePredictor()
    b = video.predict_frames(pred, _request(clip, [5, 6, 7, 8], out, lock_lens=True,
                                            lens_frames=shot), lambda e: None)
    assert a["lens"] == b["lens"]
    assert all(c["rays"] for c in pred.calls)  # lens reused from lens.npz, not re-estimated
    single = tmp_path / "single"
    video.predict_frames(FakePredictor(), _request(clip, shot, single, lock_lens=True), lambda e: None)
    for n in shot:
        with np.load(out / f"frame_{n:06d}.npz") as x, np.load(single / f"frame_{n:06d}.npz") as y:
            np.testing.assert_array_equal(x["points"], y["points"])


def test_image_sequence_source(tmp_path):
    from PIL import Image
    paths = []
    for k in range(1, 5):
        p = tmp_path / f"img_{k:04d}.png"
        Image.fromarray(frame_image(k)).save(p)
        paths.append(str(p))
    reply = video.predict_frames(FakePredictor(), _request(paths, [2, 4], tmp_path / "o") | {"video": paths},
                                 lambda e: None)
    assert reply["video"]["frames"] == 4
    with np.load(tmp_path / "o" / "frame_000004.npz") as data:
        np.testing.assert_array_equal(data["image"], frame_image(4))


def _zero_frame_clip(path: Path) -> Path:
    container = av.open(str(path), "w")
    stream = container.add_stream("ffv1", rate=24)
    stream.width, stream.height, stream.pix_fmt = 64, 48, "bgr0"
    container.start_encoding()
    container.close()
    return path


def _unknown_codec_clip(tmp_path: Path) -> Path:
    data = make_clip(tmp_path / "ok.mkv", n=2).read_bytes()
    assert data.count(b"V_FFV1") == 1  # Matroska names the codec in ASCII
    bad = tmp_path / "unknown.mkv"
    bad.write_bytes(data.replace(b"V_FFV1", b"V_ZZZZ"))
    return bad


@pytest.mark.parametrize("case,needle", [
    ("missing", "video file not found"),
    ("text", "not a readable video"),
    ("zero", "zero frames"),
    ("codec", "unsupported video codec"),
    ("range", "outside the clip"),
    ("frames", "not a 1-based frame number"),
])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, case, needle):
    clip = make_clip(tmp_path / "clip.mkv", n=4)
    frames = [1, 2]
    if case == "missing":
        clip = tmp_path / "nope.mp4"
    elif case == "text":
        clip = tmp_path / "text.mp4"
        clip.write_text("not a video")
    elif case == "zero":
        clip = _zero_frame_clip(tmp_path / "zero.mkv")
    elif case == "codec":
        clip = _unknown_codec_clip(tmp_path)
    elif case == "range":
        frames = [3, 4, 5]
    elif case == "frames":
        frames = [0, 1]
    pred = FakePredictor()
    with pytest.raises(UniK3DError) as err:
        video.predict_frames(pred, _request(clip, frames, tmp_path / "out"), lambda e: None)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg
    assert pred.calls == []
    assert not list((tmp_path / "out").glob("*.npz"))


def test_real_network_on_fixture_weights(clip, tmp_path, fixture_checkpoint):
    """The real predictor, two frames: each npz equals a plain `predict` of that video frame."""
    pytest.importorskip("torch")
    import model
    predictor = model.load(str(fixture_checkpoint("vits")), device="cpu")
    out = tmp_path / "o"
    reply = video.predict_frames(predictor, _request(clip, [2, 7], out), lambda e: None)
    assert reply["computed"] == 2
    for n in (2, 7):
        direct = predictor.predict(frame_image(n), resolution_level=0)
        with np.load(out / f"frame_{n:06d}.npz") as data:
            np.testing.assert_array_equal(data["image"], frame_image(n))
            np.testing.assert_allclose(data["points"], direct["points"], rtol=1e-5, atol=1e-5)
    json.dumps(reply)  # the reply goes over the JSON-lines protocol


@pytest.mark.parametrize("codec,suffix", [("libx264", "mp4"), ("mpeg4", "avi"), ("ffv1", "mkv")])
def test_seeking_late_in_a_long_clip_is_frame_exact(tmp_path, codec, suffix):
    """A farm chunk far into a clip seeks to a keyframe and numbers frames by timestamp: the
    pictures must be exactly those that decoding from the first frame and counting gives."""
    n = 90
    path = tmp_path / f"long.{suffix}"
    container = av.open(str(path), "w")
    stream = container.add_stream(codec, rate=25)
    stream.width, stream.height = 64, 48
    stream.pix_fmt = "bgr0" if codec == "ffv1" else "yuv420p"
    stream.gop_size = 12  # keyframes every 12 frames (B-frames too, for libx264)
    for k in range(1, n + 1):
        img = np.full((48, 64, 3), 128, np.uint8)
        img[..., 0] = 10 + 25 * (k % 10)  # frame number: units in red, tens in blue,
        img[..., 2] = 10 + 25 * (k // 10)  # in steps that survive lossy coding
        for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()
    wanted = [61, 62, 63, 75, 90]
    assert video._seek_plan(str(path), 61) is not None  # the seeking path really runs
    fast = list(video.iter_frames(path, wanted, seek_after=10))
    slow = list(video.iter_frames(path, wanted, seek_after=10**9))
    assert [f[0] for f in fast] == wanted == [f[0] for f in slow]
    for (_, a, _), (_, b, _) in zip(fast, slow):
        np.testing.assert_array_equal(a, b)
    def number(img):
        r, b = (float(img[..., c].mean()) for c in (0, 2))
        return int(round((r - 10) / 25)) + 10 * int(round((b - 10) / 25))

    assert [number(f[1]) for f in fast] == wanted
    with pytest.raises(UniK3DError, match="outside the clip"):
        list(video.iter_frames(path, [88, 91], seek_after=10))


def test_keys_limits_what_each_frame_stores(clip, tmp_path):
    video.predict_frames(FakePredictor(), _request(clip, [2], tmp_path / "o", keys=["points"]),
                         lambda e: None)
    with np.load(tmp_path / "o" / "frame_000002.npz") as data:
        assert sorted(data.files) == ["frame", "points"]
        np.testing.assert_array_equal(data["points"], FakePredictor().predict(frame_image(2))["points"])
