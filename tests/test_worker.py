"""The JSON-lines worker, run as the add-on runs it: a child process spoken to over pipes."""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
KEYS = {"points", "rays", "depth", "distance", "confidence", "intrinsics", "sh_coeffs", "image", "net_hw",
        "net_rays", "paddings"}


class Client:
    """Starts `python -u -m model.worker` like the add-on (cwd and PYTHONPATH = the repo)."""

    def __init__(self, python: str, home: Path):
        env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(home),
               "HF_HUB_CACHE": str(home / "hf"), "OMP_NUM_THREADS": "2"}
        self.proc = subprocess.Popen([python, "-u", "-m", "model.worker"], cwd=ROOT, env=env,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.next_id = 0

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def send_raw(self, text: str) -> None:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()

    def request(self, cmd: str, timeout: float = 240, **fields) -> tuple[dict, list[dict]]:
        """Send one request; return (reply, progress events seen before it)."""
        self.next_id += 1
        self.send_raw(json.dumps({"id": self.next_id, "cmd": cmd, **fields}))
        return self.reply(self.next_id, timeout)

    def reply(self, rid, timeout: float = 240) -> tuple[dict, list[dict]]:
        events = []
        while True:
            line = self.lines.get(timeout=timeout)
            assert line is not None, f"worker died: {self.proc.stderr.read()[-2000:]}"
            msg = json.loads(line)  # every stdout line must be one JSON object
            assert msg["id"] == rid, msg
            if msg.get("event") == "progress":
                events.append(msg)
                continue
            return msg, events

    def close(self) -> int:
        if self.proc.poll() is None:
            self.send_raw(json.dumps({"id": 999, "cmd": "quit"}))
        rc = self.proc.wait(timeout=60)
        for stream in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            stream.close()
        return rc


@pytest.fixture
def client(tmp_path):
    c = Client(sys.executable, tmp_path)
    yield c
    if c.proc.poll() is None:
        c.proc.kill()
        c.proc.wait()


def _photo(path: Path) -> Path:
    Image.fromarray(np.random.default_rng(5).integers(0, 256, (40, 56, 3), dtype=np.uint8)).save(path)
    return path


def test_hello_reports_torch_and_devices(client):
    reply, _ = client.request("hello")
    assert reply["ok"] is True, reply
    import torch
    assert reply["torch"] == torch.__version__.split("+")[0]
    assert "cpu" in reply["devices"]
    assert reply["python"] == ".".join(map(str, sys.version_info[:3]))
    assert client.close() == 0


def test_load_predict_keep_model_and_survive_errors(client, tmp_path, fixture_checkpoint):
    weights = fixture_checkpoint("vits")
    reply, _ = client.request("predict", image=str(_photo(tmp_path / "a.png")), out=str(tmp_path / "a.npz"))
    assert reply["ok"] is False and "no model loaded" in reply["error"]

    reply, events = client.request("load", weights=str(weights), device="cpu", allow_network=False)
    assert reply == {"id": 2, "ok": True, "arch": "vits", "weights": str(weights.resolve()),
                     "demo": False, "device": "cpu", "precision": "exact"}
    assert {e["stage"] for e in events} == {"weights"}
    reply, events = client.request("load", weights=str(weights), device="cpu")
    assert reply["ok"] and events == []  # same weights and device: the loaded model is kept

    image = _photo(tmp_path / "photo.png")
    out = tmp_path / "pred.npz"
    reply, events = client.request("predict", image=str(image), camera=None, rays=None,
                                   resolution_level=0, out=str(out))
    assert reply["ok"] is True, reply
    assert reply["out"] == str(out) and reply["seconds"] > 0
    assert [e["stage"] for e in events][:2] == ["image", "network"]
    assert all(0.0 <= e["fraction"] <= 1.0 for e in events)
    with np.load(out) as d:
        assert set(d.files) == KEYS and d["depth"].shape == (40, 56)
        assert np.array_equal(d["image"], np.asarray(Image.open(image)))

    # A packed .npy image and a camera dict, as the add-on sends them.
    np.save(tmp_path / "packed.npy", np.asarray(Image.open(image)))
    reply, _ = client.request("predict", image=str(tmp_path / "packed.npy"), resolution_level=0,
                              camera={"name": "Pinhole", "params": [40.0, 40.0, 28.0, 20.0]},
                              out=str(tmp_path / "cam.npz"))
    assert reply["ok"] is True, reply
    assert np.abs(np.load(tmp_path / "cam.npz")["rays"][20, 28] - [0, 0, 1]).max() < 2e-2

    # Request errors: one line each, no file written, and the worker stays up.
    (tmp_path / "bad.png").write_text("not an image")
    bad = [
        dict(cmd="predict", image=str(tmp_path / "bad.png"), out=str(tmp_path / "x.npz")),
        dict(cmd="predict", image=str(image), out=str(tmp_path / "nodir" / "x.npz")),
        dict(cmd="predict", image=str(image), out=str(tmp_path / "x.npz"), resolution_level=11),
        dict(cmd="predict", image=str(image), out=str(tmp_path / "x.npz"),
             camera={"name": "Pinhole", "params": [1, 2]}),
        dict(cmd="predict", image=7, out=str(tmp_path / "x.npz")),
        dict(cmd="fly"),
    ]
    for fields in bad:
        reply, _ = client.request(fields.pop("cmd"), **fields)
        assert reply["ok"] is False and reply["error"] and "\n" not in reply["error"], reply
    assert not (tmp_path / "x.npz").exists()
    client.send_raw("{this is not json")
    reply, _ = client.reply(None)
    assert reply["ok"] is False and "not JSON" in reply["error"]

    # A failed load drops the old model instead of silently predicting with it.
    reply, _ = client.request("load", weights=str(tmp_path / "missing.safetensors"))
    assert reply["ok"] is False and "missing.safetensors: no such file" in reply["error"]
    reply, _ = client.request("predict", image=str(image), out=str(tmp_path / "y.npz"))
    assert reply["ok"] is False and "no model loaded" in reply["error"]

    reply, _ = client.request("hello")
    assert reply["ok"] is True
    assert client.close() == 0
    assert sorted(p.name for p in tmp_path.glob("*.npz")) == ["cam.npz", "pred.npz"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_a_held_prediction_is_sampled_once_and_equals_the_written_one(client, tmp_path, fixture_checkpoint):
    """`predict` with hold keeps the prediction; `sample` sends its own values at the asked
    pixels (the written file's, bit for bit) and lets it go; bad requests are one line."""
    reply, _ = client.request("sample", out=str(tmp_path / "s.npz"), grids=[])
    assert reply["ok"] is False and "no prediction held" in reply["error"]
    client.request("load", weights=str(fixture_checkpoint("vits")))
    image = _photo(tmp_path / "photo.png")
    reply, _ = client.request("predict", image=str(image), resolution_level=0, out=str(tmp_path / "full.npz"),
                              hold=True)
    assert reply["ok"] and reply["held"] is True and reply["size"] == [56, 40] and reply["valid"] is True
    reply, _ = client.request("sample", out=str(tmp_path / "s.npz"),
                              grids=[{"rows": [0], "cols": [-1], "keys": ["rays"]}])
    assert reply["ok"] is False and "cols must lie in 0..55" in reply["error"]   # still held after a bad request
    rows, cols = [0, 7, 39], [0, 30, 55]
    reply, events = client.request("sample", out=str(tmp_path / "s.npz"), full=["confidence"], median=True,
                                   grids=[{"rows": rows, "cols": cols, "keys": ["points", "rays", "distance"]}])
    assert reply["ok"] and reply["bytes"] > 0 and [e["stage"] for e in events] == ["write", "write"]
    with np.load(tmp_path / "full.npz") as full, np.load(tmp_path / "s.npz") as got:
        for key in ("points", "rays", "distance"):
            np.testing.assert_array_equal(got[f"grid0_{key}"], full[key][np.ix_(rows, cols)])
        np.testing.assert_array_equal(got["confidence"], full["confidence"])
        np.testing.assert_array_equal(got["net_rays"], full["net_rays"])
        assert list(got["size"]) == [40, 56] and "points" not in got.files
        d = full["distance"]
        np.testing.assert_array_equal(got["distance_stats"], np.array([d.min(), d.max(), np.median(d)], np.float32))
    reply, _ = client.request("sample", out=str(tmp_path / "again.npz"), grids=[])
    assert reply["ok"] is False and "no prediction held" in reply["error"]   # released
    reply, _ = client.request("predict", image=str(image), resolution_level=0, out=None)
    assert reply["ok"] is False and "\"out\" must be an .npz file path" in reply["error"]
    assert client.close() == 0


def _python_without_torch(tmp_path: Path) -> str:
    for candidate in ("/usr/bin/python3", "/bin/python3"):
        if os.path.exists(candidate) and subprocess.run(
                [candidate, "-c", "import torch"], capture_output=True).returncode != 0:
            return candidate
    venv = tmp_path / "bare"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    return str(venv / "bin" / "python")


def test_hello_without_torch_names_the_interpreter(tmp_path):
    python = _python_without_torch(tmp_path)
    c = Client(python, tmp_path)
    try:
        reply, _ = c.request("hello", timeout=60)
        assert reply["ok"] is False
        assert reply["error"] == f"torch is not installed for {python}"
        reply, _ = c.request("load", weights=None, timeout=60)  # still alive, still one line
        assert reply == {"id": 2, "ok": False, "error": f"torch is not installed for {python}"}
    finally:
        assert c.close() == 0


def test_stray_output_cannot_corrupt_the_protocol(tmp_path):
    # A print() or a native library writing to fd 1 must land on stderr, not in the JSON stream.
    code = ("import os; from model.worker import _protocol_stream; p = _protocol_stream(); "
            "print('stray print'); os.write(1, b'native write\\n'); p.write('{\"id\": 1}\\n'); p.flush()")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout == '{"id": 1}\n'
    assert "stray print" in r.stderr and "native write" in r.stderr
