"""Inference precision: exact (fp32) is the default everywhere; fast runs bf16 autocast on a CPU
with native bf16 and falls back to exact, with a one-line note, on a CPU without it."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import model  # noqa: E402
from model import precision as P  # noqa: E402
from model import preprocess  # noqa: E402
from model import worker as worker_mod  # noqa: E402
from model.__main__ import build_parser as model_parser  # noqa: E402
from model.__main__ import main as model_main  # noqa: E402
from model.config import arch_from_shapes  # noqa: E402
from model.errors import UniK3DError  # noqa: E402
from model.predictor import from_state_dict  # noqa: E402

CPU = torch.device("cpu")


@pytest.fixture
def no_bf16(monkeypatch):
    """A CPU without native bf16, whatever this machine has."""
    monkeypatch.setattr(P, "native_cpu_bf16", lambda: None)


@pytest.fixture(scope="module")
def fixture_predictor(fixture_checkpoint):
    from safetensors.torch import load_file
    torch.set_num_threads(2)
    sd = load_file(str(fixture_checkpoint("vits")))
    return from_state_dict(sd, arch_from_shapes({k: v.shape for k, v in sd.items()}))


# -- the choice itself -----------------------------------------------------------------------------
def test_check_precision_accepts_the_two_names_and_rejects_others():
    assert P.check_precision(None) == "exact"
    assert P.check_precision(" Fast ") == "fast"
    for bad in ("half", "", 16, True):
        with pytest.raises(UniK3DError, match="precision .* is not one of exact, fast"):
            P.check_precision(bad)


def test_plan_on_cpu_follows_the_bf16_capability():
    exact = P.plan(CPU, "exact", cpu_bf16=lambda: "AMX-BF16")
    assert (exact.effective, exact.dtype, exact.note) == ("exact", None, "")
    fast = P.plan(CPU, "fast", cpu_bf16=lambda: "AMX-BF16")
    assert (fast.effective, fast.dtype, fast.note) == ("fast", torch.bfloat16, "")
    fallback = P.plan(CPU, "fast", cpu_bf16=lambda: None)
    assert (fallback.requested, fallback.effective, fallback.dtype) == ("fast", "exact", None)
    assert "no native bf16" in fallback.note and "running exact" in fallback.note
    assert "\n" not in fallback.note


def test_exact_on_cuda_turns_tf32_off_while_it_runs_and_restores_it():
    # cuDNN runs fp32 convolutions in TF32 by default; exact must not. The switches are plain
    # backend settings, so this runs on a machine without a GPU too.
    plan = P.plan(torch.device("cuda"), "exact")
    before = [getattr(holder, name) for holder, name, _ in P.tf32_switches()]
    assert any(v in ("tf32", True) for v in before), before  # the default this guards against
    with plan.autocast():
        inside = [getattr(holder, name) for holder, name, _ in P.tf32_switches()]
    assert all(v in ("ieee", False) for v in inside), inside
    assert [getattr(holder, name) for holder, name, _ in P.tf32_switches()] == before
    # CPU exact leaves them alone.
    with P.plan(CPU, "exact").autocast():
        assert [getattr(holder, name) for holder, name, _ in P.tf32_switches()] == before


def test_native_bf16_reads_the_cpu_flags(monkeypatch):
    monkeypatch.setattr(P, "_cpuinfo_flags", lambda: {"avx2", "avx512f", "avx512_bf16"})
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    assert P.native_cpu_bf16() == "AVX512-BF16"
    monkeypatch.setattr(P, "_cpuinfo_flags", lambda: {"avx2", "amx_tile", "amx_bf16"})
    assert P.native_cpu_bf16() == "AMX-BF16"
    monkeypatch.setattr(P, "_cpuinfo_flags", lambda: {"avx2", "fma"})
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    assert P.native_cpu_bf16() is None


# -- exact is the default everywhere ----------------------------------------------------------------
def test_exact_is_the_default_of_the_api_and_the_command_lines():
    assert inspect.signature(model.load).parameters["precision"].default == "exact"
    from model.predictor import load
    assert inspect.signature(load).parameters["precision"].default == "exact"
    assert model_parser().parse_args(["--image", "a.png", "--out", "a.npz"]).precision == "exact"
    from unik3d_blender.cli.image import build_parser as addon_parser
    assert addon_parser().parse_args(["a.png", "-o", "a.blend"]).precision == "exact"
    from unik3d_blender.cli.video import build_parser as video_parser
    assert video_parser().parse_args(["clip.mp4", "-o", "a.blend"]).precision == "exact"


def test_exact_is_the_default_of_the_options_and_the_worker_client():
    from unik3d_blender.errors import AddonError
    from unik3d_blender.pipeline.options import ReconstructOptions
    from unik3d_blender.worker.protocol import LoadSettings
    assert ReconstructOptions().precision == "exact"
    assert ReconstructOptions(precision="FAST").precision == "fast"
    with pytest.raises(AddonError, match="precision must be exact or fast, got 'half'"):
        ReconstructOptions(precision="half")
    request = LoadSettings(None, "cpu", False).request()
    assert request["precision"] == "exact"


def test_exact_is_the_default_of_the_preferences(bpy_fresh, monkeypatch, tmp_path):
    import addon_utils
    from unik3d_blender.ui import settings as addon_settings
    assert addon_settings.get_settings()["precision"] == "exact"   # add-on not enabled: the defaults
    monkeypatch.setenv("UNIK3D_WEIGHTS_DIR", str(tmp_path / "weights"))
    addon_utils.enable("unik3d_blender", default_set=True, handle_error=None)
    try:
        prefs = addon_settings.addon_preferences()
        prop = prefs.bl_rna.properties["precision"]
        assert prop.default == "exact" and prefs.precision == "exact"
        assert [item.identifier for item in prop.enum_items] == ["exact", "fast"]
        assert addon_settings.get_settings()["precision"] == "exact"
        prefs.precision = "fast"
        assert addon_settings.get_settings()["precision"] == "fast"
    finally:
        addon_utils.disable("unik3d_blender", default_set=True)


def test_worker_loads_exact_unless_asked(no_bf16, capsys):
    replies = []
    w = worker_mod.Worker(replies.append)
    w.handle(json.dumps({"id": 1, "cmd": "load", "weights": None}))
    assert replies[-1]["ok"] and replies[-1]["precision"] == "exact" and "note" not in replies[-1]
    w.handle(json.dumps({"id": 2, "cmd": "load", "weights": None, "precision": "fast"}))
    reply = replies[-1]
    assert reply["ok"] and reply["precision"] == "exact"
    assert "no native bf16" in reply["note"]
    assert "no native bf16" in capsys.readouterr().err
    w.handle(json.dumps({"id": 3, "cmd": "load", "weights": None, "precision": "bf16"}))
    assert not replies[-1]["ok"] and "precision" in replies[-1]["error"]


# -- fast without hardware support: a note, then exact numbers --------------------------------------
def test_fast_falls_back_with_one_note_and_exact_numbers(no_bf16, capsys):
    image = np.random.default_rng(5).integers(0, 256, (90, 120, 3), dtype=np.uint8)
    exact = model.load(None).predict(image)
    assert capsys.readouterr().err == ""
    fast = model.load(None, precision="fast")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("note: fast precision: this CPU has no native bf16")
    assert fast.precision == "exact"
    out = fast.predict(image)
    for key in ("rays", "distance", "confidence", "intrinsics"):
        np.testing.assert_array_equal(out[key], exact[key])


def test_model_cli_fast_on_a_cpu_without_bf16(no_bf16, tmp_path, capsys):
    from PIL import Image
    Image.fromarray(np.full((60, 80, 3), 120, np.uint8)).save(tmp_path / "grey.png")
    rc = model_main(["--image", str(tmp_path / "grey.png"), "--out", str(tmp_path / "o.npz"),
                     "--precision", "fast"])
    assert rc == 0 and (tmp_path / "o.npz").is_file()
    assert "note: fast precision: this CPU has no native bf16" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        model_main(["--image", str(tmp_path / "grey.png"), "--out", str(tmp_path / "p.npz"),
                    "--precision", "half"])
    assert stop.value.code == 2 and not (tmp_path / "p.npz").exists()


# -- fast with bf16: really bf16 inside, and close to exact ---------------------------------------
def test_fast_runs_bf16_and_stays_close_to_exact(fixture_predictor):
    pred = fixture_predictor
    image = np.random.default_rng(7).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    # A small network input (~150x196) keeps the emulated bf16 of CPUs without it quick.
    plan = preprocess.make_plan(120, 160, 9, (20_000, 30_000), pred.arch.ratio_bounds, 14)
    rgb = torch.from_numpy(image).permute(2, 0, 1).unsqueeze(0)
    seen: list[torch.dtype] = []
    hook = pred.net.pixel_encoder.blocks[3].mlp.register_forward_hook(
        lambda mod, args, out: seen.append(out.dtype))
    try:
        exact, _ = pred.run(rgb, plan)
        pred.precision_plan = P.plan(CPU, "fast", cpu_bf16=lambda: "simulated")
        fast, fast_net = pred.run(rgb, plan)
    finally:
        pred.precision_plan = P.plan(CPU, "exact")
        hook.remove()
    assert seen == [torch.float32, torch.bfloat16]
    # The camera head, the ray field and the final geometry stay fp32.
    for key in ("rays", "distance", "points", "confidence"):
        assert fast[key].dtype == torch.float32, key
    assert fast_net["intrinsics"].dtype == torch.float32
    a = exact["rays"][0].permute(1, 2, 0).numpy()
    b = fast["rays"][0].permute(1, 2, 0).numpy()
    angle = np.degrees(np.arccos(np.clip((a * b).sum(-1) / np.linalg.norm(a, axis=-1)
                                         / np.linalg.norm(b, axis=-1), -1, 1)))
    dist = np.abs(fast["distance"] - exact["distance"]).numpy() / exact["distance"].numpy()
    # The fixture weights are random, which amplifies bf16 rounding (8-bit mantissa, 0.4 % a
    # step) through 12 blocks: at full size this gives a 0.26-0.35 degree mean ray error and a
    # 0.6 % median distance error (README, trained weights: ~30x less). Bounds at about 3x that.
    assert angle.mean() < 1.0 and np.percentile(angle, 99) < 3.0
    assert np.median(dist) < 0.02
    # ...and bf16 really changed the numbers (exact vs exact is bit-identical).
    assert angle.mean() > 1e-3 and np.median(dist) > 1e-4


# -- fast on trained weights: the demo model's held-out images -------------------------------------
@pytest.fixture(scope="module")
def held_out_samples(tmp_path_factory):
    """Samples 18-25 of the held-out synthetic set (seed 99, as bench/bench_precision.py and the
    README use; 18 and 21 gave the largest fast-mode errors there), rendered in a separate
    process (bpy and torch stay out of each other's way)."""
    pytest.importorskip("bpy")
    import subprocess
    import sys
    from pathlib import Path
    out = tmp_path_factory.mktemp("held_out")
    run = subprocess.run([sys.executable, "-m", "synth", "--out", str(out), "--count", "8",
                          "--start", "18", "--seed", "99", "--size", "160x120"],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    from training.dataset import SynthDataset
    data = SynthDataset(str(out))
    return [data[k]["image"] for k in range(len(data))]


@pytest.mark.parametrize("feature, fused", [("AVX512-BF16", True), ("AVX512-BF16", False),
                                            ("AMX-BF16", False)])
def test_fast_on_the_demo_model_stays_within_the_error_bounds(held_out_samples, feature, fused, monkeypatch):
    # Every fast path a CPU takes: without AMX, the fused attention kernel compiled for an
    # AVX512-BF16 CPU (model/fused_attention.py) or, where it cannot run, the blocked bf16
    # attention over oneDNN; with AMX, torch's flash kernel. A CPU without native bf16 emulates
    # the rounding of the last two; the fused kernel needs the real instructions.
    from model import fused_attention
    if fused and not fused_attention.available(64, 64):
        pytest.skip(f"the fused kernel does not run here: {fused_attention.unavailable_reason()}")
    monkeypatch.setattr(fused_attention, "_enabled", fused)
    monkeypatch.setattr(fused_attention, "MIN_MACS", 0)     # these small images take it too
    pred = model.load(None)
    torch.set_num_threads(2)
    exact = [pred.predict(image) for image in held_out_samples]
    pred.precision_plan = P.plan(CPU, "fast", cpu_bf16=lambda: feature)
    assert pred.precision_plan.kernels == ("onednn-bf16" if feature == "AVX512-BF16" else "torch")
    calls = []
    real = fused_attention.attend
    monkeypatch.setattr(fused_attention, "attend", lambda *a: calls.append(1) or real(*a))
    fast = [pred.predict(image) for image in held_out_samples]
    assert bool(calls) == fused
    angles, rel = [], []
    for f, e in zip(fast, exact):
        a, b = f["rays"], e["rays"]
        cos = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).ravel())
        rel.append((np.abs(f["distance"] - e["distance"]) / e["distance"]).ravel())
    angles, rel = np.concatenate(angles), np.concatenate(rel)
    # The bounds fast mode is held to (README, Benchmarks); measured on these 8 images (fused /
    # blocked / flash): ray mean 0.008 / 0.023 / 0.005 deg, p99 0.034 / 0.099 / 0.028 deg,
    # distance median 0.10 / 0.11 / 0.10 %.
    assert angles.mean() <= 0.1 and np.percentile(angles, 99) <= 0.3, (angles.mean(), np.percentile(angles, 99))
    assert np.median(rel) <= 0.003, np.median(rel)
    assert angles.mean() > 1e-4 and np.median(rel) > 1e-5     # bf16 really ran
