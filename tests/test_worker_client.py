"""The worker client against a fake worker (tests/fake_worker, the real protocol without torch):
start/hello, blocking and polled requests, events, crashes, kills, the registry."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from unik3d_blender.worker import client as worker_client
from unik3d_blender.errors import AddonError
from unik3d_blender.worker.protocol import LoadSettings

FAKE_ROOT = Path(__file__).resolve().parent / "fake_worker"
PY = sys.executable


@pytest.fixture
def worker():
    w = worker_client.Worker(PY, root=FAKE_ROOT)
    yield w
    w.kill()


@pytest.fixture(autouse=True)
def _no_leftover_workers():
    yield
    worker_client.shutdown_all()


def test_start_says_hello_and_requests_get_their_reply(worker):
    hello = worker.start()
    assert hello["ok"] and hello["devices"] == ["cpu"]
    assert worker.alive()
    reply = worker.request({"cmd": "load", "weights": None, "device": "cpu", "allow_network": False})
    assert reply["ok"] and reply["arch"] == "vits"
    bad = worker.request({"cmd": "frobnicate"})
    assert bad["ok"] is False and "frobnicate" in bad["error"]
    assert worker.alive()   # a request error does not end the worker


def test_events_reach_the_callback(worker, tmp_path):
    worker.start()
    worker.ensure_loaded(None)
    events = []
    out = str(tmp_path / "p.npz")
    reply = worker.request({"cmd": "predict", "image": "x.png", "camera": None, "rays": None,
                            "resolution_level": 9, "out": out}, on_event=events.append)
    assert reply["ok"] and os.path.isfile(out)
    assert [e["fraction"] for e in events] == [0.5, 1.0]
    assert all(e["stage"] == "network" for e in events)


def test_submit_and_poll_never_block(worker, tmp_path):
    worker.start()
    worker.ensure_loaded(None)
    rid = worker.submit({"cmd": "predict", "image": "slow.png", "out": str(tmp_path / "p.npz")})
    # The fake's slow predict says nothing for 60 s: a poll that waited for a line would return
    # its events then, not an empty list now.
    assert worker.poll() == []
    worker.kill()   # cancel: the slow predict never finishes
    assert not worker.alive()
    assert isinstance(rid, int)


def test_polled_reply_and_events_arrive(worker, tmp_path):
    worker.start()
    worker.ensure_loaded(None)
    rid = worker.submit({"cmd": "predict", "image": "x.png", "out": str(tmp_path / "p.npz")})
    got = []
    deadline = time.time() + 20
    while time.time() < deadline and not any("ok" in m for m in got):
        got += worker.poll()
        time.sleep(0.01)
    assert [m.get("event") for m in got] == ["progress", "progress", None]
    assert got[-1]["id"] == rid and got[-1]["ok"]


def test_ensure_loaded_loads_once_per_weights(worker, tmp_path):
    log = tmp_path / "log.jsonl"
    os.environ["FAKE_LOG"] = str(log)
    try:
        worker.start()
        worker.ensure_loaded(None)
        worker.ensure_loaded(None)
        worker.ensure_loaded(LoadSettings("/w/other.safetensors"))
    finally:
        del os.environ["FAKE_LOG"]
    cmds = [json.loads(line)["cmd"] for line in log.read_text().splitlines()]
    assert cmds == ["hello", "load", "load"]


def test_missing_weights_is_a_clear_error(worker):
    worker.start()
    with pytest.raises(AddonError, match="missing.safetensors: weights not found"):
        worker.ensure_loaded(LoadSettings("/w/missing.safetensors"))


def test_interpreter_not_found_names_it():
    w = worker_client.Worker("/no/such/python3", root=FAKE_ROOT)
    with pytest.raises(AddonError, match=r"Python interpreter not found: /no/such/python3"):
        w.start()


def test_no_torch_names_the_interpreter(monkeypatch):
    monkeypatch.setenv("FAKE_NO_TORCH", "1")
    w = worker_client.Worker(PY, root=FAKE_ROOT)
    with pytest.raises(AddonError) as info:
        w.start()
    assert "torch is not installed" in str(info.value) and PY in str(info.value)
    assert not w.alive()


def test_interpreter_without_our_model_package_reports_its_error(tmp_path):
    w = worker_client.Worker(PY, root=tmp_path)   # no model/ there
    with pytest.raises(AddonError) as info:
        w.start()
    msg = str(info.value)
    assert "stopped" in msg and "model" in msg and "\n" not in msg


def test_crash_mid_request_is_one_clear_line_and_next_run_gets_a_fresh_worker(tmp_path):
    w1 = worker_client.get_worker(PY, FAKE_ROOT)
    assert worker_client.get_worker(PY, FAKE_ROOT) is w1      # reused across runs
    pid1 = w1.hello["pid"]
    w1.ensure_loaded(None)
    with pytest.raises(AddonError) as info:
        w1.request({"cmd": "predict", "image": "crash.png", "out": str(tmp_path / "p.npz")})
    msg = str(info.value)
    assert "Segmentation fault in the network" in msg and "139" in msg and "\n" not in msg
    assert not w1.alive()
    w2 = worker_client.get_worker(PY, FAKE_ROOT)
    assert w2 is not w1 and w2.alive() and w2.hello["pid"] != pid1


def test_a_second_run_is_refused_while_the_worker_is_busy(tmp_path):
    """One request at a time: while a run waits for its reply, another run (image while a strip
    runs, or the reverse) is refused in one line instead of swallowing the first run's replies."""
    w = worker_client.get_worker(PY, FAKE_ROOT)
    w.ensure_loaded(None)
    assert worker_client.live_worker(PY, FAKE_ROOT) is w and not w.busy
    w.submit({"cmd": "predict", "image": "x.png", "out": str(tmp_path / "p.npz")})
    assert w.busy
    for start in (worker_client.get_worker, worker_client.live_worker):
        with pytest.raises(AddonError, match="busy with another reconstruction") as info:
            start(PY, FAKE_ROOT)
        assert "\n" not in str(info.value)
    deadline = time.time() + 20
    while w.busy and time.time() < deadline:
        w.poll()
        time.sleep(0.01)
    assert not w.busy  # its reply read, the worker serves the next run
    assert worker_client.get_worker(PY, FAKE_ROOT) is w


def test_an_interrupted_blocking_request_leaves_no_busy_worker(tmp_path):
    """Ctrl-C or a cancelling callback while waiting: the worker (still computing a reply no one
    will read) is stopped, so the next run gets a fresh one instead of "busy"."""
    w = worker_client.get_worker(PY, FAKE_ROOT)
    w.ensure_loaded(None)

    def cancel(_msg):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        w.request({"cmd": "predict", "image": "x.png", "out": str(tmp_path / "p.npz")}, on_event=cancel)
    assert not w.alive() and not w.busy
    fresh = worker_client.get_worker(PY, FAKE_ROOT)
    assert fresh is not w and fresh.alive()


def test_killed_worker_gives_an_error_on_poll(worker, tmp_path):
    worker.start()
    worker.ensure_loaded(None)
    worker.submit({"cmd": "predict", "image": "slow.png", "out": str(tmp_path / "p.npz")})
    worker.proc.kill()            # killed from outside (OOM killer, user)
    deadline = time.time() + 10
    msgs = []
    while time.time() < deadline and not msgs:
        msgs = worker.poll()
        time.sleep(0.01)
    assert msgs and msgs[-1]["dead"] and msgs[-1]["ok"] is False
    assert "killed by signal 9" in msgs[-1]["error"]


def test_shutdown_all_stops_every_worker():
    w = worker_client.get_worker(PY, FAKE_ROOT)
    proc = w.proc
    worker_client.shutdown_all()
    assert proc.wait(timeout=5) is not None
    assert not w.alive()


def test_default_python(monkeypatch):
    monkeypatch.setenv("UNIK3D_PYTHON", "/opt/torch/bin/python")
    assert worker_client.default_python() == "/opt/torch/bin/python"
    monkeypatch.delenv("UNIK3D_PYTHON")
    pytest.importorskip("bpy")
    # in the bpy module this process's python is the venv one, which has torch
    assert worker_client.default_python() == sys.executable


def test_worker_reads_a_prediction_the_addon_can_load(worker, tmp_path):
    from unik3d_blender.prediction import Prediction
    worker.start()
    worker.ensure_loaded(None)
    img = np.zeros((5, 7, 3), np.uint8)
    img[0, 0] = 255
    np.save(tmp_path / "img.npy", img)
    out = tmp_path / "p.npz"
    worker.request({"cmd": "predict", "image": str(tmp_path / "img.npy"), "out": str(out)})
    pred = Prediction.load(out)
    assert (pred.height, pred.width) == (5, 7)
    np.testing.assert_array_equal(pred.image, img)
