"""`python -m model frames`: a farm node's Infer task, no Blender. It writes the files the
add-on's worker writes, refuses bad input in one line with nothing written, resumes a killed
task frame-exactly, and lets chunks of one shot run into one folder at the same time."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("av")

from model import frames_cli  # noqa: E402
from synth.tracked_shot import make_clip  # noqa: E402
from tests.test_worker import Client  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LEVEL = ["--resolution-level", "0"]


def frames_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "model", "frames", *map(str, args)]


def run_frames(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run(frames_cmd(*args), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def files(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for path in sorted(folder.glob("frame_*.npz")):
        with np.load(path, allow_pickle=False) as data:
            out[path.name] = {k: data[k] for k in data.files}
    return out


def assert_same_frames(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for name in a:
        assert sorted(a[name]) == sorted(b[name]), name
        for key in a[name]:
            np.testing.assert_array_equal(a[name][key], b[name][key], err_msg=f"{name}:{key}")


def listing(folder: Path) -> dict[str, float]:
    return {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} if folder.exists() else {}


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> Path:
    return make_clip(tmp_path_factory.mktemp("farm_clip") / "plate.mkv", n=8)


@pytest.fixture(scope="module")
def reference(clip, tmp_path_factory) -> dict:
    """All 8 frames in one run: what every split of the work must reproduce."""
    out = tmp_path_factory.mktemp("ref") / "frames"
    res = run_frames(clip, "--frames", "1-8", "--out", out, *LEVEL)
    assert res.returncode == 0, res.stderr
    return files(out)


def test_the_files_are_the_ones_the_worker_writes_for_a_strip(clip, reference, tmp_path):
    """The real worker process, asked as the add-on asks for a strip's frames, writes the same
    files, key for key and bit for bit; the folder also records what made them."""
    client = Client(sys.executable, tmp_path)
    try:
        reply, _ = client.request("load", weights=None, device="cpu")
        assert reply["ok"], reply
        client.send_raw(json.dumps({"id": 2, "cmd": "predict_frames", "video": str(clip), "frames": [2, 3, 4],
                                    "camera": None, "rays": None, "resolution_level": 0,
                                    "out_dir": str(tmp_path / "w"), "lock_lens": False, "lens_samples": 5,
                                    "keys": list(frames_cli.KEYS)}))
        reply = {"event": None}
        while "event" in reply:   # frame events, then the reply
            reply = json.loads(client.lines.get(timeout=240))
        assert reply["ok"], reply
    finally:
        client.close()
    worker = files(tmp_path / "w")
    assert sorted(next(iter(worker.values()))) == sorted([*frames_cli.KEYS, "frame"])
    assert_same_frames(worker, {k: v for k, v in reference.items() if k in worker})
    assert all(int(reference[f"frame_{n:06d}.npz"]["frame"]) == n for n in range(1, 9))


def test_the_folder_records_its_settings(clip, tmp_path):
    res = run_frames(clip, "--frames", "3-3", "--out", tmp_path / "c", *LEVEL, "-q")
    assert res.returncode == 0 and res.stderr == "", res.stderr
    record = json.loads((tmp_path / "c" / "predictions.json").read_text())
    assert record["format"] == frames_cli.FORMAT and record["resolution_level"] == 0
    assert record["video"] == {"frames": 8, "width": 64, "height": 48} and record["fps"] == 24.0
    assert record["model"]["demo"] is True and record["lock_lens"] is False
    assert [p.name for p in (tmp_path / "c").glob("frame_*")] == ["frame_000003.npz"]


@pytest.mark.parametrize("args,needle", [
    (["{tmp}/none.mkv", "--frames", "1-2"], "video file not found"),
    (["{tmp}", "--frames", "1-2"], "is a folder, not a video file"),
    (["{clip}", "--frames", "7-9"], "frames 7-9 are outside the clip (it has 8 frames"),
    (["{clip}", "--frames", "1-x"], "--frames '1-x': expected A-B"),
    (["{clip}", "--frames", "4-2"], "expected 1 <= A <= B"),
    (["{clip}", "--frames", "1-2", "--resolution-level", "12"], "resolution_level 12"),
    (["{clip}", "--frames", "1-2", "--lens-frames", "1-8"], "need --lock-lens"),
    (["{clip}", "--frames", "1-2", "--lock-lens", "--lens-samples", "0"], "--lens-samples 0"),
    (["{clip}", "--frames", "1-8", "--chunk-start", "1"], "go together"),
    (["{clip}", "--frames", "1-8", "--chunk-start", "1", "--chunk-size", "3", "--frame-count", "9"],
     "cut for 9"),
    (["{clip}", "--frames", "1-2", "--precision", "half"], "invalid choice: 'half'"),
    (["{clip}", "--frames", "1-2", "--weights", "{tmp}/none.safetensors"], "none.safetensors"),
])
def test_bad_input_is_one_line_exit_2_and_nothing_written(clip, tmp_path, args, needle):
    out = tmp_path / "new" / "frames"
    res = run_frames(*LEVEL, *[a.format(clip=clip, tmp=tmp_path) for a in args], "--out", out)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1 and needle in lines[0], res.stderr
    assert not (tmp_path / "new").exists()


def test_an_output_that_is_a_file_is_refused(clip, tmp_path):
    (tmp_path / "taken").write_text("x")
    res = run_frames(clip, "--frames", "1", "--out", tmp_path / "taken", *LEVEL)
    assert res.returncode == 2 and "is a file, expected a folder" in res.stderr
    assert (tmp_path / "taken").read_text() == "x"


def test_a_folder_of_other_settings_is_refused_and_left_as_it_was(clip, tmp_path):
    out = tmp_path / "c"
    assert run_frames(clip, "--frames", "1-2", "--out", out, *LEVEL, "-q").returncode == 0
    before = listing(out)
    for args, needle in ((["--frames", "3-4", "--resolution-level", "1"], "another resolution level"),
                         (["--frames", "3-4", *LEVEL, "--precision", "fast"], "another precision")):
        res = run_frames(clip, *args, "--out", out)
        assert res.returncode == 2 and needle in res.stderr and len(res.stderr.splitlines()) == 1, res.stderr
        assert listing(out) == before
    other = make_clip(tmp_path / "other.mkv", n=4, w=32, h=24)
    res = run_frames(other, "--frames", "1-2", "--out", out, *LEVEL)
    assert res.returncode == 2 and "another video" in res.stderr and listing(out) == before


def test_three_chunks_at_once_into_one_folder_give_the_single_run(clip, reference, tmp_path):
    """OpenJD's chunks of 1-8 started together on one folder; a half-written file that another
    chunk has in flight (frame 8 here) is not touched by the chunks that do not own it."""
    out = tmp_path / "c"
    out.mkdir()
    in_flight = out / "frame_000008.npz.tmp424242"
    in_flight.write_bytes(b"being written by another task")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs = [subprocess.Popen(frames_cmd(clip, "--frames", chunk, "--out", out, *LEVEL), cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for chunk in ("1-3", "4-6")]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    assert in_flight.exists()
    res = run_frames(clip, "--frames", "7,8", "--out", out, *LEVEL)   # the chunk that owns frame 8
    assert res.returncode == 0, res.stderr
    assert not in_flight.exists()
    assert_same_frames(files(out), reference)


def test_a_killed_task_resumes_frame_exactly(tmp_path):
    """SIGKILL mid-chunk (a preempted node), then the same task again: the frames written are
    kept, the rest are made, and the folder equals an uninterrupted run."""
    long_clip = make_clip(tmp_path / "long.mkv", n=30)
    out = tmp_path / "c"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(frames_cmd(long_clip, "--frames", "1-30", "--out", out, *LEVEL), cwd=ROOT,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not list(out.glob("frame_*.npz")):
        assert proc.poll() is None and time.monotonic() < deadline, "no frame before the kill"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list(out.glob("frame_*.npz")))
    assert 1 <= done < 30, done
    res = run_frames(long_clip, "--frames", "1-30", "--out", out, *LEVEL)
    assert res.returncode == 0, res.stderr
    assert f"{30 - done} frames predicted, {done} already there" in res.stderr
    assert not list(out.glob("*.tmp*"))
    ref = run_frames(long_clip, "--frames", "1-30", "--out", tmp_path / "ref", *LEVEL, "-q")
    assert ref.returncode == 0
    assert_same_frames(files(out), files(tmp_path / "ref"))


def test_range_step_chunks_pick_their_frames(clip, reference, tmp_path):
    """A job without task chunking: task k gets --chunk-start 1 + 3k of the shot's 8 frames."""
    out = tmp_path / "c"
    res = run_frames(clip, "--frames", "1-8", "--chunk-start", "4", "--chunk-size", "3", "--frame-count", "8",
                     "--out", out, *LEVEL, "-q")
    assert res.returncode == 0, res.stderr
    assert_same_frames(files(out), {f"frame_{n:06d}.npz": reference[f"frame_{n:06d}.npz"] for n in (4, 5, 6)})


def test_a_locked_lens_is_estimated_once_and_every_chunk_conditions_on_it(clip, tmp_path):
    out = tmp_path / "c"
    lens = ["--lock-lens", "--lens-frames", "1-8", "--lens-samples", "3"]
    res = run_frames(clip, "--frames", "1-8", "--lens-only", "--lens-samples", "3", "--out", out, *LEVEL)
    assert res.returncode == 0 and "locked lens hFoV" in res.stderr, res.stderr
    assert not list(out.glob("frame_*")) and (out / "lens.npz").exists()
    stamp = (out / "lens.npz").stat().st_mtime_ns
    for chunk in ("1-4", "5-8"):
        assert run_frames(clip, "--frames", chunk, *lens, "--out", out, *LEVEL, "-q").returncode == 0
    assert (out / "lens.npz").stat().st_mtime_ns == stamp
    single = run_frames(clip, "--frames", "1-8", *lens, "--out", tmp_path / "one", *LEVEL, "-q")
    assert single.returncode == 0
    assert_same_frames(files(out), files(tmp_path / "one"))
    res = run_frames(clip, "--frames", "1-2", "--lock-lens", "--out", out, *LEVEL)
    assert res.returncode == 2 and "another lens frames" in res.stderr, res.stderr


@pytest.mark.parametrize("out", ["/proc/unik3d_frames", "/proc/unik3d/frames", "/sys/unik3d_frames"])
def test_an_output_folder_that_cannot_be_made_is_one_line_exit_2(clip, out):
    """Root may write anywhere by its permissions; /proc and /sys take no new files even then."""
    res = run_frames(clip, "--frames", "1", "--out", out, *LEVEL)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1 and f"{out}: --out cannot be written in" in lines[0], res.stderr
