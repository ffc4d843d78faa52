"""Official weights through the worker (huggingface_hub in the runtime), against a loopback
stand-in for the Hub (tests/hf_fake_hub.py; nothing leaves this machine): a complete, verified
snapshot folder, progress, cancel that kills the worker and a next try that resumes, a corrupted
transfer refused, and the online-access rule."""
from __future__ import annotations

import sys
import time

import pytest

from tests.hf_fake_hub import FakeHub, write_checkpoint

REPO = "lpiccinelli/unik3d-vits"


@pytest.fixture
def hub(tmp_path, monkeypatch):
    root = tmp_path / "hub"
    served = write_checkpoint(root, REPO)
    with FakeHub(root) as fake:
        # The worker inherits these: huggingface_hub talks to the loopback server only.
        monkeypatch.setenv("HF_ENDPOINT", fake.endpoint)
        monkeypatch.setenv("no_proxy", "127.0.0.1")
        monkeypatch.setenv("HF_HUB_DISABLE_TELEMETRY", "1")
        monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
        yield fake, served


def _download(dest, **kwargs):
    from unik3d_blender.ui.operators import download_hub_weights
    return download_hub_weights("vits", dest, online=True, python=sys.executable, **kwargs)


def test_download_writes_a_complete_verified_snapshot(bpy_fresh, hub, tmp_path) -> None:
    fake, (config, tensors) = hub
    seen: list[float] = []
    folder = _download(tmp_path / "w", progress=seen.append)
    assert folder == tmp_path / "w" / "unik3d-vits"
    assert (folder / "model.safetensors").read_bytes() == tensors
    assert (folder / "config.json").read_bytes() == config
    assert "CC BY-NC-SA 4.0" in (folder / "LICENSE-WEIGHTS.txt").read_text()
    assert sorted(p.name for p in folder.iterdir()) == ["LICENSE-WEIGHTS.txt", "config.json", "model.safetensors"]
    assert seen and seen == sorted(seen) and seen[-1] == pytest.approx(1.0)
    assert sorted(p.name for p in (tmp_path / "w").iterdir()) == ["unik3d-vits"]


def test_an_interrupted_transfer_resumes_where_it_stopped(bpy_fresh, hub, tmp_path) -> None:
    fake, _ = hub
    # Larger than huggingface_hub's 10 MiB read size, so that whole reads arrive before the break.
    _, tensors = write_checkpoint(fake.root, REPO, size=24 << 20)
    fake.drop_after = 21 << 20           # the connection breaks after 21 MiB
    seen: list[float] = []
    folder = _download(tmp_path / "w", progress=seen.append)
    assert (folder / "model.safetensors").read_bytes() == tensors
    # huggingface_hub asked for the rest only, from the last whole read before the break.
    assert fake.ranges == [f"bytes={20 << 20}-"]
    assert seen == sorted(seen) and seen[-1] == pytest.approx(1.0)


def test_cancel_kills_the_worker_and_leaves_nothing(bpy_fresh, hub, tmp_path) -> None:
    from unik3d_blender.errors import AddonError
    fake, (_, tensors) = hub
    fake.stall_after = 1 << 20           # the first transfer hangs after 1 MiB
    t0 = time.monotonic()

    def cancelled() -> bool:             # the artist presses Esc once the transfer has stalled
        return fake.gets >= 1 and time.monotonic() - t0 > 3

    with pytest.raises(AddonError, match="Download cancelled"):
        _download(tmp_path / "w", cancelled=cancelled)
    assert time.monotonic() - t0 < 30    # the stalled worker was killed, not waited for
    assert list((tmp_path / "w").iterdir()) == []
    folder = _download(tmp_path / "w")   # and the next try works
    assert (folder / "model.safetensors").read_bytes() == tensors


def test_corrupted_or_missing_files_leave_nothing_usable(bpy_fresh, hub, tmp_path) -> None:
    from unik3d_blender.errors import AddonError
    fake, _ = hub
    fake.wrong_sha.add("model.safetensors")
    with pytest.raises(AddonError) as info:
        _download(tmp_path / "w")
    assert len(str(info.value).splitlines()) == 1
    assert "SHA-256" in str(info.value) and REPO in str(info.value)
    assert not (tmp_path / "w" / "unik3d-vits").exists()
    fake.wrong_sha.clear()
    (fake.root / REPO / "model.safetensors").unlink()
    with pytest.raises(AddonError, match=rf"Could not download {REPO}: .*404"):
        _download(tmp_path / "w")
    assert not (tmp_path / "w" / "unik3d-vits").exists()


def test_download_needs_online_access_and_a_known_variant(bpy_fresh, hub, tmp_path) -> None:
    from unik3d_blender.errors import AddonError
    from unik3d_blender.ui.operators import download_hub_weights
    fake, _ = hub
    with pytest.raises(AddonError, match=r"Online access is off \(Preferences > System > Network\)"):
        download_hub_weights("vits", tmp_path / "w", python=sys.executable)  # Blender's setting: off
    with pytest.raises(AddonError, match="Unknown UniK3D variant 'vitx'"):
        download_hub_weights("vitx", tmp_path / "w", online=True, python=sys.executable)
    assert fake.gets == 0 and not (tmp_path / "w").exists()
