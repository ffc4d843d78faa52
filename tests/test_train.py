"""Training loop, data pipeline and fine-tuning: tiny networks, tiny images, a few CPU steps."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch is not installed here (scripts/setup.sh installs it)")

import model  # noqa: E402
from training import losses  # noqa: E402
from model.config import ARCHS, arch_from_config, arch_from_shapes  # noqa: E402
from model.errors import UniK3DError  # noqa: E402
from model.network import UniK3D, expected_shapes  # noqa: E402
from training.train import (TrainConfig, forward_train, grad_scale, gt_probability, lr_factor, main,  # noqa: E402
                         parse_arch, read_state, train)
from training.train_data import Augment, SampleSet, make_example, read_finetune_sample, scan_folder, scan_folders  # noqa: E402
from model.weights import config_for, load_checkpoint, write_checkpoint  # noqa: E402

TINY = "c32-l4-h2-d32"
SIZE = "56x42"


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny networks run fastest on one thread (and the test machine's cores are shared)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def room(h: int, w: int, hfov_deg: float, seed: int) -> dict:
    """A pinhole view of a floor and a back wall: exact rays and distances, a texture that
    tells the two apart."""
    rng = np.random.default_rng(seed)
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2)
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d = np.stack([(uu - w / 2) / f, (vv - h / 2) / f, np.ones_like(uu)], -1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    wall, floor = rng.uniform(3, 6), rng.uniform(1.2, 1.8)
    t_wall = wall / d[..., 2]
    with np.errstate(divide="ignore"):
        t_floor = np.where(d[..., 1] > 1e-6, floor / np.maximum(d[..., 1], 1e-9), np.inf)
    t = np.minimum(t_wall, t_floor)
    p = d * t[..., None]
    check = (np.floor(p[..., 0] * 2) + np.floor(p[..., 2] * 2)) % 2
    colour = np.where((t_floor < t_wall)[..., None], [200, 120, 60], [60, 120, 200])
    img = (colour * (0.6 + 0.4 * check[..., None])).astype(np.uint8)
    return {"image": img, "rays": d.astype(np.float32), "distance": t.astype(np.float32),
            "mask": np.ones((h, w), bool), "name": f"room{seed}", "f": f}


def tiny_cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(out=str(tmp_path / "run"), arch=TINY, steps=6, batch=2, size=SIZE, lr=1e-3,
                encoder_lr=1e-3, warmup=2, log_every=1, threads=1, jitter=0.0, gamma=0.0,
                grayscale=0.0, zoom=(1.0, 1.0), hflip=0.0, save_every=1000)
    base.update(kw)
    return TrainConfig(**base)


def write_synth(folder, samples, groups=None, meta=True) -> None:
    """A folder in the docs/DATASET.md layout (meta.json, ID.png, ID.npz, ID.json)."""
    from PIL import Image
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, s in enumerate(samples):
        sid, group = f"{i:06d}", (groups[i] if groups else "pinhole")
        h, w = s["image"].shape[:2]
        Image.fromarray(s["image"]).save(folder / f"{sid}.png")
        np.savez_compressed(folder / f"{sid}.npz", rays=s["rays"], distance=s["distance"],
                            depth=s["distance"] * s["rays"][..., 2], mask=s["mask"],
                            object_index=np.ones((h, w), np.uint16))
        (folder / f"{sid}.json").write_text(json.dumps({"id": sid, "group": group,
                                                        "scene": {"layout": "room"}}))
        entries.append({"id": sid, "group": group, "size": [w, h]})
    if meta:
        (folder / "meta.json").write_text(json.dumps({"format": "unik3d-synth", "version": 1,
                                                      "count": len(entries), "samples": entries}))


def two_rooms() -> SampleSet:
    return SampleSet.from_samples([room(42, 56, 60, 0), room(42, 56, 90, 1)])


# ------------------------------------------------------------------------------ the pieces

def test_grad_choker_scales_the_gradient_only():
    x = torch.ones(3, requires_grad=True)
    y = grad_scale(x, 0.1)
    assert torch.equal(y, x)
    (2 * y).sum().backward()
    assert x.grad.tolist() == pytest.approx([0.2, 0.2, 0.2])


def test_gt_curriculum_and_schedule():
    assert gt_probability(0, 100) == 1.0
    assert gt_probability(100, 100) == pytest.approx(1 - math.tanh(1.0))
    assert gt_probability(10_000, 100) < 1e-6
    assert gt_probability(5, 0) == 0.0
    # warm-up is linear to the base lr, the cosine ends at the final lr
    assert lr_factor(0, 100, 10, 1e-3, 1e-6) == pytest.approx(1e-4)
    assert lr_factor(9, 100, 10, 1e-3, 1e-6) == pytest.approx(1e-3)
    assert lr_factor(55, 100, 10, 1e-3, 1e-6) == pytest.approx((1e-3 + 1e-6) / 2)
    assert lr_factor(100, 100, 10, 1e-3, 1e-6) == pytest.approx(1e-6)


def _angular_grad(detach_rays: bool, use_gt: bool) -> float:
    torch.manual_seed(0)
    net = UniK3D(parse_arch(TINY)).train()
    ex = make_example(room(42, 56, 70, 3), (42, 56), np.random.default_rng(0))
    x, rays, dist = ex["image"][None], ex["rays"][None], ex["distance"][None]
    out = forward_train(net, x, rays, torch.tensor([use_gt]), detach_rays=detach_rays)
    losses.distance_loss(out["distance"], dist).backward()
    ang = net.pixel_decoder.angular_module
    return sum(float(p.grad.abs().sum()) for p in ang.parameters() if p.grad is not None)


def test_detached_rays_keep_the_depth_loss_out_of_the_camera_head():
    assert _angular_grad(detach_rays=True, use_gt=False) == 0.0
    assert _angular_grad(detach_rays=False, use_gt=False) > 0.0
    # Conditioned on GT rays, the distance does not depend on the predicted camera at all.
    assert _angular_grad(detach_rays=False, use_gt=True) == 0.0


def test_example_crop_flip_and_normalisation():
    s = room(42, 84, 80, 4)      # wider than the training size: cropped, never resized
    rng = np.random.default_rng(1)
    ex = make_example(s, (42, 56), rng, Augment(zoom=(1, 1), full_view=1.0, hflip=0.0, jitter=0,
                                                  gamma=0, grayscale=0))
    rays = ex["rays"].numpy().transpose(1, 2, 0)
    left = int(np.argmin(np.abs(s["rays"][0, :, 0] - rays[0, 0, 0])))
    np.testing.assert_allclose(rays, s["rays"][:, left:left + 56], atol=1e-6)
    np.testing.assert_allclose(ex["distance"][0].numpy(), s["distance"][:, left:left + 56])
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    img = (ex["image"].numpy().transpose(1, 2, 0) * std + mean) * 255
    np.testing.assert_allclose(img, s["image"][:, left:left + 56], atol=1e-3)
    flipped = make_example(s, (42, 84), rng, Augment(zoom=(1, 1), full_view=1.0, hflip=1.0, jitter=0,
                                                       gamma=0, grayscale=0))
    fr = flipped["rays"].numpy().transpose(1, 2, 0)
    np.testing.assert_allclose(fr[:, ::-1, 0], -s["rays"][..., 0], atol=1e-6)   # mirrored: x -> -x
    np.testing.assert_allclose(fr[:, ::-1, 1:], s["rays"][..., 1:], atol=1e-6)
    np.testing.assert_allclose(flipped["distance"][0].numpy()[:, ::-1], s["distance"])


def test_example_zoom_keeps_rays_unit_and_unknown_pixels_unknown():
    s = room(42, 56, 60, 5)
    s["rays"][:5] = np.nan                 # top rows: no GT ray
    s["distance"][:, :4] = np.nan          # left columns: no GT distance
    ex = make_example(s, (42, 56), np.random.default_rng(2), Augment(zoom=(1.3, 1.3), full_view=0.0))
    r = ex["rays"]
    known = torch.isfinite(r).all(0)
    assert 0 < int(known.sum()) < 42 * 56
    assert torch.allclose(r[:, known].norm(dim=0), torch.ones(int(known.sum())), atol=1e-5)
    assert not bool(ex["mask"][0][~torch.isfinite(ex["distance"][0])].any())


# ----------------------------------------------------------------------------- training

def test_loss_goes_down_and_checkpoint_loads_back(tmp_path):
    cfg = tiny_cfg(tmp_path, steps=30, log_every=5, ema=0.9)
    lines: list[str] = []
    result = train(cfg, two_rooms(), log=lines.append)
    hist = result["history"]
    assert hist[0]["step"] == 1 and hist[-1]["step"] == 30
    assert hist[-1]["loss"] < 0.75 * hist[0]["loss"]
    assert hist[-1]["depth"] < hist[0]["depth"] and hist[-1]["camera"] < hist[0]["camera"]
    assert any("steps/s" in line and "ETA" in line and "camera" in line for line in lines)
    out = tmp_path / "run"
    # Official layout, strict validation, and the EMA weights in the safetensors file.
    ckpt = load_checkpoint(out)
    assert ckpt.arch.embed_dim == 32 and ckpt.arch.depth == 4 and ckpt.arch.num_heads == 2
    assert ckpt.arch.pixels_bounds == (42 * 56 // 2, 42 * 56)
    state = read_state(out)
    shadow = state["ema"]["shadow"]
    for k, v in ckpt.state_dict.items():
        assert torch.equal(v, shadow[k].cpu()), k
    assert not torch.equal(ckpt.state_dict["pixel_encoder.pos_embed"], state["model"]["pixel_encoder.pos_embed"])
    pred = model.load(str(out))
    res = pred.predict(room(42, 56, 60, 0)["image"])
    assert res["points"].shape == (42, 56, 3) and np.isfinite(res["points"]).all()
    logged = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    assert [e["step"] for e in logged] == [e["step"] for e in hist]


@pytest.mark.parametrize("prefetch", [0, 2])
def test_resume_continues_the_step_count_and_the_same_run(tmp_path, prefetch):
    lines: list[str] = []
    # Augmentations on, so that the data RNG matters; batches made ahead in a thread or not.
    aug = dict(zoom=(1.0, 1.4), hflip=0.5, jitter=0.3, prefetch=prefetch)
    full = train(tiny_cfg(tmp_path, out=str(tmp_path / "full"), ema=0.0, **aug), two_rooms(),
                 log=lambda s: None)
    train(tiny_cfg(tmp_path, out=str(tmp_path / "part"), ema=0.0, stop_at=4, **aug), two_rooms(),
          log=lines.append)
    assert read_state(tmp_path / "part")["step"] == 4
    rest = train(tiny_cfg(tmp_path, out=str(tmp_path / "part"), ema=0.0, **aug), two_rooms(), resume=True,
                 log=lines.append)
    assert any("resuming from step 4" in line for line in lines)
    assert rest["step"] == 6 and [e["step"] for e in rest["history"]] == [5, 6]
    # Same data, same RNG, same optimizer state: the resumed run ends where the uninterrupted one did.
    assert rest["history"][-1]["loss"] == pytest.approx(full["history"][-1]["loss"], rel=1e-4)
    a, b = read_state(tmp_path / "full")["model"], read_state(tmp_path / "part")["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-6)


def test_cli_trains_from_a_synth_folder_and_resumes(tmp_path, capsys):
    data = tmp_path / "data"
    write_synth(data, [room(42, 56, 60, 0), room(42, 56, 90, 1), room(42, 56, 75, 2)])
    out = tmp_path / "cli"
    args = ["--data", str(data), "--out", str(out), "--arch", TINY, "--size", SIZE, "--batch", "2",
            "--threads", "1", "--log-every", "1", "--no-photometric"]
    assert main(args + ["--steps", "5", "--stop-at", "3"]) == 0
    assert main(["--out", str(out), "--resume"]) == 0
    text = capsys.readouterr().out
    assert "3 samples" in text and "resuming from step 3 of 5" in text and "step 5/5" in text
    assert read_state(out)["step"] == 5
    model.load(str(out))


def test_synth_folders_with_and_without_meta(tmp_path):
    rooms = [room(42, 56, 60, 0), room(42, 56, 90, 1), room(42, 84, 75, 2)]
    write_synth(tmp_path / "a", rooms, groups=["pinhole", "fisheye", "pinhole"])
    every = scan_folder(tmp_path / "a")
    assert len(every) == 3 and every.aspects == pytest.approx([56 / 42, 56 / 42, 2.0])
    only = scan_folder(tmp_path / "a", groups=["fisheye"])
    assert len(only) == 1
    np.testing.assert_array_equal(only[0]["distance"], rooms[1]["distance"])
    write_synth(tmp_path / "b", rooms[:2], meta=False)
    bare = scan_folder(tmp_path / "b")
    assert len(bare) == 2
    np.testing.assert_array_equal(bare[1]["rays"], rooms[1]["rays"])
    with pytest.raises(UniK3DError, match="meta.json"):
        scan_folder(tmp_path / "b", groups=["pinhole"])
    # Folders are pooled: a folder given twice is sampled twice as often (how the demo's stage 5
    # weights its pinholes, docs/FINETUNE.md).
    pooled = scan_folders([tmp_path / "a", tmp_path / "b", tmp_path / "b"])
    assert len(pooled) == 7
    np.testing.assert_array_equal(pooled[5]["rays"], pooled[3]["rays"])
    assert pooled.aspects[3:] == pytest.approx([56 / 42] * 4)


@pytest.mark.parametrize("args,needle", [
    (["--size", "50x42"], "multiples of 14"),
    (["--arch", "vitx"], "--arch 'vitx'"),
    (["--data", "/nonexistent/folder"], "no such folder"),
    (["--steps", "0"], "--steps 0"),
])
def test_cli_bad_input_is_one_line(tmp_path, capsys, args, needle):
    data = tmp_path / "data"
    write_synth(data, [room(42, 56, 60, 0)])
    base = {"--data": str(data), "--size": SIZE, "--arch": TINY, "--steps": "1"}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v
    argv = ["--out", str(tmp_path / "o")] + [x for kv in base.items() for x in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0]


def test_resume_takes_new_learning_rates_from_the_command_line(tmp_path, capsys):
    data = tmp_path / "data"
    write_synth(data, [room(42, 56, 60, 0), room(42, 56, 90, 1)])
    out = tmp_path / "run"
    args = ["--data", str(data), "--out", str(out), "--arch", TINY, "--size", SIZE, "--batch", "2",
            "--threads", "1", "--log-every", "1", "--no-photometric", "--warmup", "0",
            "--final-lr", "1e-3"]
    assert main(args + ["--steps", "4", "--stop-at", "2", "--lr", "1e-3", "--encoder-lr", "1e-3"]) == 0
    capsys.readouterr()
    # A constant schedule (final = base) at 5e-4, so the logged rate is exactly the new one.
    assert main(["--out", str(out), "--resume", "--lr", "5e-4", "--encoder-lr", "5e-4",
                 "--final-lr", "5e-4"]) == 0
    text = capsys.readouterr().out
    assert "resuming from step 2" in text
    rates = [float(line.split("lr ")[1].split()[0]) for line in text.splitlines() if line.startswith("step ")]
    assert rates and all(r == pytest.approx(5e-4) for r in rates), text


def test_resume_without_state_is_one_line(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "none"), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err


# -------------------------------------------------------------------------- fine-tuning

def write_finetune(folder, samples, kind="depth") -> None:
    from PIL import Image
    folder.mkdir(parents=True, exist_ok=True)
    for i, s in enumerate(samples):
        h, w = s["image"].shape[:2]
        Image.fromarray(s["image"]).save(folder / f"shot{i}.jpg", quality=95)
        value = s["distance"] * s["rays"][..., 2] if kind == "depth" else s["distance"]
        np.save(folder / f"shot{i}.{kind}.npy", value.astype(np.float32))
        cam = {"name": "Pinhole", "params": [s["f"], s["f"], w / 2, h / 2]}
        (folder / f"shot{i}.json").write_text(json.dumps({"camera": cam}))


def test_finetune_reader_turns_depth_and_camera_into_rays_and_distance(tmp_path):
    s = room(42, 56, 70, 6)
    write_finetune(tmp_path / "ft", [s])
    got = read_finetune_sample(tmp_path / "ft", "shot0")
    np.testing.assert_allclose(got["rays"], s["rays"], atol=1e-5)
    np.testing.assert_allclose(got["distance"], s["distance"], rtol=1e-5)
    assert got["mask"].all()
    # 16-bit millimetre PNG + depth_scale is read the same way
    from PIL import Image
    mm = np.round(s["distance"] * s["rays"][..., 2] * 1000).astype(np.uint16)
    (tmp_path / "ft" / "shot0.depth.npy").unlink()
    Image.fromarray(mm).save(tmp_path / "ft" / "shot0.depth.png")
    meta = json.loads((tmp_path / "ft" / "shot0.json").read_text())
    (tmp_path / "ft" / "shot0.json").write_text(json.dumps({**meta, "depth_scale": 0.001}))
    got = read_finetune_sample(tmp_path / "ft", "shot0")
    np.testing.assert_allclose(got["distance"], s["distance"], rtol=2e-3)
    assert len(scan_folder(tmp_path / "ft")) == 1


def test_finetune_reader_needs_a_camera(tmp_path):
    write_finetune(tmp_path / "ft", [room(42, 56, 70, 6)])
    (tmp_path / "ft" / "shot0.json").unlink()
    with pytest.raises(UniK3DError, match="camera"):
        read_finetune_sample(tmp_path / "ft", "shot0")


def test_finetune_command_lowers_the_loss_and_writes_a_loadable_checkpoint(tmp_path, capsys):
    from training.finetune import main as finetune_main
    torch.manual_seed(0)
    arch = parse_arch(TINY)
    base = UniK3D(arch)
    from training.train import init_weights
    init_weights(base, 3)
    start = tmp_path / "start"
    write_checkpoint(base.state_dict(), start, arch)
    data = tmp_path / "ft"
    write_finetune(data, [room(42, 56, 60, 7), room(42, 56, 80, 8)], kind="distance")
    out = tmp_path / "tuned"
    code = finetune_main(["--weights", str(start), "--data", str(data), "--out", str(out), "--steps", "20",
                          "--size", SIZE, "--lr", "1e-3", "--encoder-lr", "1e-4", "--warmup", "2",
                          "--threads", "1", "--log-every", "5", "--no-photometric", "--no-hflip"])
    assert code == 0, capsys.readouterr().err
    logged = [json.loads(x) for x in (out / "train_log.jsonl").read_text().splitlines()]
    assert logged[-1]["loss"] < logged[0]["loss"]
    tuned = load_checkpoint(out)
    assert tuned.arch.embed_dim == arch.embed_dim and tuned.arch.pixels_bounds == arch.pixels_bounds
    changed = [k for k, v in base.state_dict().items() if not torch.equal(v, tuned.state_dict[k])]
    assert "pixel_decoder.radial_module.to_latents.weight" in changed
    # Encoder LayerNorms are frozen by default when fine-tuning.
    assert "pixel_encoder.blocks.0.norm1.weight" not in changed
    config = json.loads((out / "config.json").read_text())
    assert config["training"]["init"].endswith("model.safetensors")


def test_finetune_needs_weights(tmp_path, capsys):
    from training.finetune import main as finetune_main
    assert finetune_main(["--data", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "--weights" in capsys.readouterr().err


# ------------------------------------------------------------------------ small arch

def test_vitt_is_recognised_from_shapes_and_config():
    vitt = ARCHS["vitt"]
    assert (vitt.embed_dim, vitt.depth, vitt.num_heads, vitt.hidden_dim) == (192, 12, 3, 128)
    shapes = expected_shapes(vitt)
    assert set(shapes) == set(expected_shapes(ARCHS["vits"]))   # same tensor names as the official
    assert arch_from_shapes(shapes) == vitt
    assert arch_from_config(config_for(vitt), shapes) == vitt
    assert sum(math.prod(s) for s in shapes.values()) < 10_000_000


def test_non_finite_updates_are_skipped_then_refused(tmp_path, monkeypatch):
    import training.train as mt
    real = mt.losses.total_loss
    calls = {"n": 0}

    def flaky(*args, **kw):
        terms = real(*args, **kw)
        calls["n"] += 1
        if calls["n"] == 2 or calls.get("always"):
            terms["loss"] = terms["loss"] * float("nan")
        return terms

    monkeypatch.setattr(mt.losses, "total_loss", flaky)
    lines: list[str] = []
    result = train(tiny_cfg(tmp_path, steps=3), two_rooms(), log=lines.append)
    assert result["step"] == 3 and calls["n"] == 4
    assert sum("update skipped" in line for line in lines) == 1
    calls["always"] = True
    monkeypatch.setattr(mt, "MAX_SKIPS", 3)
    with pytest.raises(UniK3DError, match="3 non-finite updates in a row"):
        train(tiny_cfg(tmp_path, out=str(tmp_path / "nan"), steps=3), two_rooms(), log=lambda s: None)


def test_accumulation_averages_the_gradients_of_its_batches():
    from contextlib import nullcontext

    from training.train import _accumulate, init_weights
    ex = [make_example(room(42, 56, a, i), (42, 56), np.random.default_rng(i)) for i, a in enumerate((60, 90))]
    batches = [{k: v[None] for k, v in e.items()} for e in ex]

    class Fixed:
        def __init__(self, items):
            self.items = list(items)

        def next(self):
            return self.items.pop(0)

    def grads(items, accum):
        torch.manual_seed(0)
        net = UniK3D(parse_arch(TINY)).train()
        init_weights(net, 0)
        cfg = TrainConfig(batch=1, accum=accum)
        terms, ok = _accumulate(net, Fixed(items), torch.device("cpu"), nullcontext(), 0.0, cfg)
        assert ok
        return terms, {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}

    t_a, g_a = grads(batches[:1], 1)
    t_b, g_b = grads(batches[1:], 1)
    t_ab, g_ab = grads(batches, 2)
    assert float(t_ab["loss"]) == pytest.approx((float(t_a["loss"]) + float(t_b["loss"])) / 2, rel=1e-5)
    for n in g_ab:
        torch.testing.assert_close(g_ab[n], (g_a[n] + g_b[n]) / 2, rtol=1e-4, atol=1e-7)


def test_validation_loss_is_reported_and_recorded(tmp_path):
    write_synth(tmp_path / "val", [room(42, 56, 60, 0), room(42, 56, 90, 1)])
    lines: list[str] = []
    result = train(tiny_cfg(tmp_path, steps=30, log_every=10, val=[str(tmp_path / "val")], val_every=10,
                            ema=0.9), two_rooms(), log=lines.append)
    val = result["validation"]
    assert [v["step"] for v in val] == [10, 20, 30]
    assert val[-1]["loss"] < val[0]["loss"]
    assert sum("validation loss" in line for line in lines) == 3
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["training"]["validation"]["loss"] == pytest.approx(val[-1]["loss"])


def test_big_samples_are_downscaled_once_on_reading(tmp_path):
    from training.train_data import shrink
    big = room(84, 112, 70, 9)
    small = shrink(check(big), 56)
    assert small["image"].shape == (42, 56, 3)
    # Same camera at half the resolution: the rays of the 42 x 56 pixel grid (bilinear on a
    # smooth field is within a fraction of a degree).
    ref = room(42, 56, 70, 9)
    cos = np.clip((small["rays"] * ref["rays"]).sum(-1), -1, 1)
    assert np.degrees(np.arccos(cos)).max() < 0.2
    assert set(np.unique(small["distance"])) <= set(np.unique(big["distance"]))
    write_synth(tmp_path / "big", [big])
    s = scan_folder(tmp_path / "big")
    s.max_side = 56
    assert s[0]["image"].shape == (42, 56, 3)


def check(sample):
    from training.train_data import check_sample
    return check_sample({k: v for k, v in sample.items() if k != "f"})


def test_mixed_batches_crop_every_kind_of_sample_to_one_shape():
    from training.train_data import Batcher
    photo, pano = room(42, 56, 60, 0), room(28, 56, 90, 1)
    samples = SampleSet.from_samples([photo, pano])
    sizes = [(42, 56), (28, 56)]
    pure = Batcher(samples, sizes, 4, Augment(zoom=(1, 1), full_view=1.0), seed=0)
    mixed = Batcher(samples, sizes, 4, Augment(zoom=(1, 1), full_view=1.0), seed=0, mix=1.0)

    def kinds(batch):   # which source each example came from, told by its FoV
        return {round(float(v), 1) for v in losses.rays_hfov(batch["rays"])}

    for _ in range(10):
        assert len(kinds(pure.next())) == 1      # one aspect bucket, one source per batch
    seen = [kinds(mixed.next()) for _ in range(20)]
    assert any(len(k) == 2 for k in seen)       # both sources, cropped to the batch's shape


def test_init_run_keeps_the_inference_band_unless_told_a_new_one(tmp_path):
    """A fine-tune at a new size must be able to move the band that inference picks its size from."""
    first = tiny_cfg(tmp_path, out=str(tmp_path / "first"), steps=2, ema=0.0)
    train(first, two_rooms(), log=lambda s: None)
    assert load_checkpoint(tmp_path / "first").arch.pixels_bounds == (42 * 56 // 2, 42 * 56)
    same = tiny_cfg(tmp_path, out=str(tmp_path / "same"), steps=2, ema=0.0, size="84x56",
                    init=str(tmp_path / "first"))
    train(same, two_rooms(), log=lambda s: None)
    assert load_checkpoint(tmp_path / "same").arch.pixels_bounds == (42 * 56 // 2, 42 * 56)
    moved = tiny_cfg(tmp_path, out=str(tmp_path / "moved"), steps=2, ema=0.0, size="84x56",
                     init=str(tmp_path / "first"), infer_pixels="2352,4704")
    train(moved, two_rooms(), log=lambda s: None)
    assert load_checkpoint(tmp_path / "moved").arch.pixels_bounds == (2352, 4704)
    assert model.load(str(tmp_path / "moved")).predict(room(42, 56, 60, 0)["image"])["points"].shape == (42, 56, 3)
