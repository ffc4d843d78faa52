"""Checkpoint loading: valid layouts load, and broken or hostile files are refused with one line."""
from __future__ import annotations

import json
import os
import pickle
import struct
from pathlib import Path

import pytest
import torch

from model import weights
from model.config import ARCHS, arch_from_shapes
from model.errors import UniK3DError
from model.weights import load_checkpoint, write_checkpoint


def _manifest(official: Path, arch: str) -> dict[str, list[int]]:
    return json.loads((official / f"keys_{arch}.json").read_text())


@pytest.fixture(autouse=True)
def manifest_shapes(official_dir, monkeypatch):
    """Validate against the official manifests when the network module has not landed yet."""
    try:
        from model.network import expected_shapes  # noqa: F401
    except ImportError:
        monkeypatch.setattr(weights, "expected_shapes",
                            lambda arch: {k: tuple(v) for k, v in _manifest(official_dir, arch.name).items()})
    return lambda arch: _manifest(official_dir, arch)


def write_sparse(path: Path, shapes: dict[str, list[int]], dtypes: dict[str, str] | None = None) -> Path:
    """A valid safetensors file of all-zero tensors, written sparse so that it costs no disk or time."""
    sizes = {"F32": 4, "F16": 2, "I64": 8}
    header, offset = {}, 0
    for name, shape in shapes.items():
        dtype = (dtypes or {}).get(name, "F32")
        n = sizes[dtype]
        for d in shape:
            n *= d
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [offset, offset + n]}
        offset += n
    raw = json.dumps(header).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)) + raw)
        f.truncate(8 + len(raw) + offset)
    return path


def refused(weights_arg, *, match: str, **kw) -> str:
    with pytest.raises(UniK3DError) as info:
        load_checkpoint(weights_arg, **kw)
    msg = str(info.value)
    assert "\n" not in msg
    assert match in msg, msg
    return msg


def test_fixture_checkpoint_loads_with_values(fixture_checkpoint, official_dir):
    path = fixture_checkpoint("vits")
    ckpt = load_checkpoint(path)
    manifest = _manifest(official_dir, "vits")
    assert ckpt.arch == ARCHS["vits"] and not ckpt.demo
    assert ckpt.source == str(path.resolve())
    assert list(ckpt.state_dict) == list(manifest) or set(ckpt.state_dict) == set(manifest)
    gamma = ckpt.state_dict["pixel_encoder.blocks.0.ls1.gamma"]
    assert gamma.dtype == torch.float32 and 0.5 <= float(gamma.min()) and float(gamma.max()) <= 1.0


def test_sparse_vits_loads(tmp_path, manifest_shapes):
    ckpt = load_checkpoint(write_sparse(tmp_path / "w.safetensors", manifest_shapes("vits")))
    assert ckpt.arch == ARCHS["vits"] and len(ckpt.state_dict) == 368
    assert float(ckpt.state_dict["pixel_encoder.norm.weight"].abs().sum()) == 0.0


@pytest.mark.parametrize("arch", ["vits", "vitb", "vitl"])
def test_architecture_from_header_shapes(tmp_path, manifest_shapes, arch):
    # Header only: the larger models would cost seconds to read even as sparse zeros.
    path = write_sparse(tmp_path / "w.safetensors", manifest_shapes(arch))
    shapes, dtypes = weights.read_safetensors_header(path)
    assert set(dtypes.values()) == {"F32"}
    found = arch_from_shapes(shapes)
    assert found == ARCHS[arch]
    assert found.output_idx == ((6, 12, 18, 24) if arch == "vitl" else (3, 6, 9, 12))
    weights.validate_shapes(shapes, weights.expected_shapes(found), path)


def test_truncated_safetensors(tmp_path, manifest_shapes):
    path = write_sparse(tmp_path / "w.safetensors", manifest_shapes("vits"))
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size - 1000)
    refused(path, match="truncated")
    with open(path, "r+b") as f:  # cut inside the JSON header
        f.truncate(100)
    refused(path, match="truncated")


def test_text_empty_and_missing_files(tmp_path):
    text = tmp_path / "model.safetensors"
    text.write_text("this is not a checkpoint, just some text\n" * 3)
    refused(text, match=f"{text}: ")
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    refused(empty, match="empty file")
    empty_bin = tmp_path / "empty.bin"
    empty_bin.write_bytes(b"")
    refused(empty_bin, match="empty file")
    text_bin = tmp_path / "notes.pth"
    text_bin.write_text("hello\n")
    refused(text_bin, match="not a checkpoint (neither safetensors nor a PyTorch")
    refused(tmp_path / "nope.safetensors", match="no such file or folder")


def test_hostile_header_sizes(tmp_path):
    path = tmp_path / "w.safetensors"
    path.write_bytes(struct.pack("<Q", 2**63) + b"{}")
    refused(path, match="header size")
    path.write_bytes(struct.pack("<Q", 50_000_000) + b'{"a": 1}')
    refused(path, match="truncated")
    path.write_bytes(struct.pack("<Q", 8) + b"[1,2,3] ")
    refused(path, match="corrupt safetensors header")
    deep = b"[" * 100_000 + b"]" * 100_000
    path.write_bytes(struct.pack("<Q", len(deep)) + deep)
    refused(path, match="corrupt safetensors header")
    bad = json.dumps({"x": {"dtype": "F32", "shape": [4], "data_offsets": [0, 8]}}).encode()
    path.write_bytes(struct.pack("<Q", len(bad)) + bad + b"\0" * 16)
    refused(path, match="tensor x size does not match")


def test_missing_tensor_named_with_shape(tmp_path, manifest_shapes):
    shapes = manifest_shapes("vits")
    del shapes["pixel_decoder.radial_module.to_depth_hr.2.weight"]
    msg = refused(write_sparse(tmp_path / "w.safetensors", shapes),
                  match="tensor pixel_decoder.radial_module.to_depth_hr.2.weight is missing")
    assert "[1, 32, 1, 1]" in msg


def test_wrong_shape_gives_both_shapes(tmp_path, manifest_shapes):
    shapes = manifest_shapes("vits")
    shapes["pixel_decoder.angular_module.project_deg2.weight"] = [1024, 256]
    path = write_sparse(tmp_path / "model.safetensors", shapes)
    refused(path, match=f"{path}: tensor pixel_decoder.angular_module.project_deg2.weight has shape "
                        "[1024, 256], expected [1280, 256]")


def test_extra_tensor_named(tmp_path, manifest_shapes):
    shapes = manifest_shapes("vitb")
    shapes["pixel_decoder.surprise.weight"] = [3, 3]
    refused(write_sparse(tmp_path / "w.safetensors", shapes),
            match="unexpected tensor pixel_decoder.surprise.weight with shape [3, 3]")


def test_not_a_unik3d_checkpoint(tmp_path):
    refused(write_sparse(tmp_path / "w.safetensors", {"encoder.weight": [4, 4]}),
            match="not a UniK3D checkpoint")


def test_integer_dtype_refused(tmp_path, manifest_shapes):
    path = write_sparse(tmp_path / "w.safetensors", manifest_shapes("vits"),
                        {"pixel_encoder.norm.weight": "I64"})
    refused(path, match="tensor pixel_encoder.norm.weight has dtype I64, expected floating point")


def test_folder_without_weights_and_bad_config(tmp_path, manifest_shapes):
    refused(tmp_path, match="folder has no model.safetensors")
    write_sparse(tmp_path / "model.safetensors", manifest_shapes("vits"))
    (tmp_path / "config.json").write_text("{not json")
    refused(tmp_path, match="config.json: not a readable JSON config")


def test_snapshot_folder_config_sets_architecture(tmp_path, manifest_shapes):
    write_sparse(tmp_path / "model.safetensors", manifest_shapes("vits"))
    config = weights.config_for(ARCHS["vits"])
    config["model"]["pixel_encoder"]["output_idx"] = [2, 5, 8, 12]
    config["data"]["shape_constraints"].update(pixels_min=100_000, pixels_max=300_000)
    (tmp_path / "config.json").write_text(json.dumps(config))
    ckpt = load_checkpoint(tmp_path)
    assert ckpt.arch.output_idx == (2, 5, 8, 12)
    assert ckpt.arch.pixels_bounds == (100_000, 300_000)
    assert ckpt.source == str((tmp_path / "model.safetensors").resolve())


def test_write_checkpoint_round_trip(tmp_path, fixture_checkpoint):
    original = load_checkpoint(fixture_checkpoint("vits"))
    folder = write_checkpoint(original.state_dict, tmp_path / "snap", original.arch,
                              config={**weights.config_for(original.arch), "demo": True})
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    again = load_checkpoint(folder)
    assert again.arch == original.arch and again.demo
    key = "pixel_decoder.angular_module.latents_pos"
    assert torch.equal(again.state_dict[key], original.state_dict[key])


def test_bin_state_dict_with_wrapper(tmp_path, fixture_checkpoint):
    sd = load_checkpoint(fixture_checkpoint("vits")).state_dict
    path = tmp_path / "pytorch_model.bin"
    torch.save({"state_dict": sd, "epoch": 3}, path)
    ckpt = load_checkpoint(tmp_path)  # a snapshot folder holding only the .bin
    key = "pixel_encoder.pos_embed"
    assert ckpt.arch.name == "vits" and torch.equal(ckpt.state_dict[key], sd[key])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    refused(path, match="truncated or corrupt")


class _Payload:
    """Unpickling this runs a shell command (what a hostile checkpoint would do)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.mark.parametrize("writer", ["torch.save", "pickle-p2", "pickle-p4"])
def test_pickle_payload_never_runs(tmp_path, writer):
    marker = tmp_path / "pwned"
    path = tmp_path / "model.pth"
    payload = {"pixel_encoder.pos_embed": torch.zeros(1), "x": _Payload(marker)}
    if writer == "torch.save":
        torch.save(payload, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(payload, f, protocol=2 if writer == "pickle-p2" else 4)
    refused(path, match="refusing to unpickle")
    assert not marker.exists()


def test_non_tensor_pickle_refused(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], path)
    refused(path, match="not a checkpoint (expected a dict of tensors")


def test_hub_id_needs_network(tmp_path, monkeypatch):
    import huggingface_hub.constants as hub_constants
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.chdir(tmp_path)
    msg = refused("lpiccinelli/unik3d-vits", match="lpiccinelli/unik3d-vits: not a local file")
    assert "--allow-network" in msg


def test_default_weights_without_demo(tmp_path, monkeypatch):
    monkeypatch.setattr(weights, "DEMO_DIR", tmp_path / "weights_demo")
    refused(None, match="no weights configured")


def _hub_cache(tmp_path: Path, monkeypatch) -> Path:
    import huggingface_hub.constants as hub_constants
    cache = tmp_path / "hub"
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    return cache


def test_hub_id_from_cache_works_offline(tmp_path, monkeypatch, manifest_shapes):
    cache = _hub_cache(tmp_path, monkeypatch)
    repo = cache / "models--lpiccinelli--unik3d-vits"
    snap = repo / "snapshots" / ("a" * 40)
    snap.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("a" * 40)
    write_sparse(snap / "model.safetensors", manifest_shapes("vits"))
    (snap / "config.json").write_text(json.dumps(weights.config_for(ARCHS["vits"])))
    monkeypatch.chdir(tmp_path)
    ckpt = load_checkpoint("lpiccinelli/unik3d-vits", allow_network=False)
    assert ckpt.arch.name == "vits"
    assert ckpt.source == str((snap / "model.safetensors").resolve())


def test_hub_download_with_progress_and_bin_fallback(tmp_path, monkeypatch, fixture_checkpoint):
    import huggingface_hub
    from huggingface_hub import errors as hub_errors
    _hub_cache(tmp_path, monkeypatch)
    remote = tmp_path / "remote"
    remote.mkdir()
    sd = load_checkpoint(fixture_checkpoint("vits")).state_dict
    torch.save(sd, remote / "pytorch_model.bin")
    (remote / "config.json").write_text(json.dumps(weights.config_for(ARCHS["vits"])))
    asked = []

    def fake_download(repo_id, filename, *, local_files_only=False, tqdm_class=None, **kw):
        asked.append((filename, local_files_only))
        if repo_id != "lpiccinelli/unik3d-vits" and not local_files_only:
            raise ConnectionError("no route to host\nretry later")
        if local_files_only:
            raise hub_errors.LocalEntryNotFoundError("not cached")
        if not (remote / filename).exists():
            raise hub_errors.EntryNotFoundError(f"{filename} not in repo")
        bar = tqdm_class(total=4, disable=True)
        bar.update(2)
        bar.update(2)
        bar.close()
        return str(remote / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    seen = []
    ckpt = load_checkpoint("lpiccinelli/unik3d-vits", allow_network=True,
                           progress=lambda stage, f: seen.append((stage, f)))
    assert ckpt.source == str((remote / "pytorch_model.bin").resolve())
    assert ("model.safetensors", False) in asked and ("pytorch_model.bin", False) in asked
    assert ("download", 1.0) in seen and ("download", 0.5) in seen
    assert seen[-1] == ("weights", 1.0)
    refused("nobody/nothing", match="nobody/nothing: download failed (no route to host)",
            allow_network=True)
