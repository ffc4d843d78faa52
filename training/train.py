"""Training UniK3D with the paper's losses, from scratch or from a checkpoint.

    python -m training.train --data DIR [DIR ...] --out OUT [--arch vitt] [--steps 2000]
                          [--size 224x168,280x140] [--batch 4] [--device cpu|cuda] [--resume]

OUT receives `config.json` + `model.safetensors` (the official HF layout; the EMA weights unless
--save-raw), loadable with `model.load(OUT)`, and `train_state.pt` (raw weights, optimizer, EMA,
step, data RNG, config) from which `--resume` continues. Progress lines go to stdout, and one
JSON line per logged step to OUT/train_log.jsonl.

Camera-conditioning measures of the paper, each an option:
- the predicted rays given to the radial module are detached (--no-detach-rays to undo);
- the gradient into the encoder's class tokens is scaled by 0.1 (GradChoker; --token-grad);
- GT-camera curriculum: each sample is conditioned on its GT rays with probability
  p = 1 − tanh(step / τ) (--gt-tau τ, default half the run; 0 = never).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import re
import sys
import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from . import losses
from model.angular import ray_field
from model.config import ARCHS, Arch, default_output_idx
from .ema import EMA
from model.errors import UniK3DError
from model.network import UniK3D
from .train_data import Augment, Batcher, Prefetcher, SampleSet, parse_sizes, scan_folders

STATE_FILE = "train_state.pt"
MAX_SKIPS = 20   # consecutive non-finite updates before a run gives up
LOG_FILE = "train_log.jsonl"


@dataclass
class TrainConfig:
    data: list[str] = field(default_factory=list)
    groups: list[str] | None = None         # synthetic camera groups to use (pinhole, fisheye, pano)
    out: str = ""
    arch: str = "vitt"
    init: str | None = None                 # start from these weights (fine-tuning)
    steps: int = 2000
    batch: int = 4
    accum: int = 1                          # batches whose gradients are summed per update
    size: str = "224x168"                   # WIDTHxHEIGHT[,WIDTHxHEIGHT...], multiples of 14
    lr: float = 5e-4                        # decoder
    encoder_lr: float = 5e-4
    final_lr: float = 1e-6
    warmup: int = 100
    weight_decay: float = 0.1
    clip: float = 1.0
    ema: float = 0.999                      # 0 = no EMA
    save_raw: bool = False                  # write the raw weights instead of the EMA ones
    save_fp16: bool = False                 # write model.safetensors in float16 (half the size)
    detach_rays: bool = True
    token_grad: float = 0.1
    gt_tau: float | None = None             # None = steps / 2
    freeze_encoder_norm: bool = False
    loss_weights: dict = field(default_factory=lambda: dict(losses.WEIGHTS))
    quantile: float = 0.1
    zoom: tuple = (1.0, 1.4)
    full_view: float = 0.3
    fov_max_deg: float | None = None        # the FoV term skips samples wider than this
    camera_max_deg: float | None = None     # both camera terms skip samples wider than this
    mix_aspects: float = 0.0                # fraction of batches mixing all samples, cropped to one shape
    hflip: float = 0.5
    jitter: float = 0.3
    gamma: float = 0.3
    grayscale: float = 0.1
    device: str = "cpu"
    amp: bool = False                       # bf16 autocast on CUDA
    threads: int = 0
    seed: int = 0
    log_every: int = 10
    save_every: int = 500
    demo: bool = False                      # mark the written config.json as a demo model
    infer_pixels: str | None = None         # "LOW,HIGH" inference pixel band (default: derived, or the init's)
    stop_at: int | None = None              # save and stop at this step (resumable); not saved
    time_limit: float | None = None         # save and stop after this many seconds; not saved
    cache: bool = True
    val: list[str] = field(default_factory=list)   # held-out folders scored every val_every steps
    val_every: int = 500
    prefetch: int | None = None             # batches made ahead in a thread; None = 2 on CUDA, 0 on CPU

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("stop_at"), d.pop("time_limit")   # per invocation, never inherited by --resume
        d["zoom"] = list(self.zoom)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in names}
        if "zoom" in kwargs:
            kwargs["zoom"] = tuple(kwargs["zoom"])
        return cls(**kwargs)


# ------------------------------------------------------------------------------ network

class _GradScale(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, factor: float) -> torch.Tensor:
        ctx.factor = factor
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad * ctx.factor, None


def grad_scale(x: torch.Tensor, factor: float) -> torch.Tensor:
    """Identity forward, gradient × factor backward (the official GradChoker)."""
    if factor == 1.0 or not x.requires_grad:
        return x
    return _GradScale.apply(x, factor)


def _fp32(device: torch.device):
    return torch.autocast(device_type=device.type, enabled=False) if device.type == "cuda" else nullcontext()


def forward_train(net: UniK3D, x: torch.Tensor, gt_rays: torch.Tensor | None = None,
                  use_gt: torch.Tensor | None = None, detach_rays: bool = True,
                  token_grad: float = 0.1) -> dict[str, torch.Tensor]:
    """Training forward (gradients on) reusing the network's modules.

    x: normalised images (B, 3, H, W). The camera loss needs the *predicted* rays, so they are
    always returned; the radial module is conditioned on the GT rays of the samples where
    `use_gt` (B,) is True (and the GT is known), else on the predicted rays, detached if asked."""
    B, _, H, W = x.shape
    dec = net.pixel_decoder
    feats, cls = net.pixel_encoder(x)
    features = dec.input_adapter(feats)
    tokens = torch.cat(dec.camera_token_adapter([grad_scale(c, token_grad) for c in cls]), dim=1)
    K, sh = dec.angular_module(tokens, H, W)
    with _fp32(x.device):
        rays = ray_field(K, sh, H, W)
    cond = rays.detach() if detach_rays else rays
    if gt_rays is not None and use_gt is not None and bool(use_gt.any()):
        known = torch.isfinite(gt_rays).all(dim=1, keepdim=True)
        gt = torch.where(known, torch.nan_to_num(gt_rays), cond.detach())
        cond = torch.where(use_gt.view(B, 1, 1, 1).to(x.device), gt.to(cond.dtype), cond)
    logd, logc, _ = dec.radial_module(features, cond)
    distance = torch.exp(logd.float().clamp(-8.0, 8.0) + 2.0)
    confidence = torch.exp(logc.float().clamp(-8.0, 10.0))
    return {"rays": rays, "distance": distance, "confidence": confidence, "intrinsics": K}


def gt_probability(step: int, tau: float) -> float:
    """p = 1 − tanh(step / τ): conditioning on GT rays early, on predictions later."""
    if tau <= 0:
        return 0.0
    return 1.0 - math.tanh(step / tau)


@torch.no_grad()
def init_weights(net: UniK3D, seed: int = 0) -> None:
    """From-scratch init: truncated-normal (0.02) Linear weights and embeddings, zero biases;
    LayerScale gains and conv layers keep the values the modules set."""
    gen = torch.Generator().manual_seed(seed)

    def tn(t: torch.Tensor, std: float = 0.02) -> None:
        t.copy_((torch.randn(t.shape, generator=gen) * std).clamp(-2 * std, 2 * std))

    for m in net.modules():
        if isinstance(m, nn.Linear):
            tn(m.weight)
            if m.bias is not None:
                m.bias.zero_()
    enc = net.pixel_encoder
    tn(enc.pos_embed)
    enc.cls_token.copy_(torch.randn(enc.cls_token.shape, generator=gen) * 1e-6)
    enc.register_tokens.zero_()
    enc.mask_token.zero_()
    tn(net.pixel_decoder.radial_module.to_latents.weight)
    tn(net.pixel_decoder.angular_module.latents_pos)
    # level_embeds: orthonormal rows (unused in the forward pass, kept for the official layout).
    d = net.pixel_decoder.level_embeds.shape[-1]
    q, _ = torch.linalg.qr(torch.randn(d, 4, generator=gen))
    net.pixel_decoder.level_embeds.copy_(q.T.reshape(1, 1, 4, d))


def parse_arch(text: str) -> Arch:
    """A named architecture (vits, vitb, vitl, vitt) or a custom one written
    `c{width}-l{blocks}-h{heads}-d{decoder width}`, e.g. c192-l8-h3-d128 (taps at every quarter)."""
    if text in ARCHS:
        return ARCHS[text]
    m = re.fullmatch(r"c(\d+)-l(\d+)-h(\d+)-d(\d+)", str(text))
    if not m:
        raise UniK3DError(f"--arch {text!r}: choose from {', '.join(ARCHS)} "
                          "or write c<width>-l<blocks>-h<heads>-d<width>")
    c, depth, heads, d = (int(g) for g in m.groups())
    if depth < 4 or depth % 4 or c % heads or c % 32 or d % 32:
        raise UniK3DError(f"--arch {text}: need blocks a multiple of 4, width divisible by the heads, "
                          "both widths multiples of 32")
    return Arch(f"custom-c{c}-d{depth}-h{d}", c, depth, heads, default_output_idx(depth), d)


def inference_pixels(cfg: TrainConfig) -> tuple[int, int]:
    """Pixel-count band written to config.json for a model trained from scratch. A network
    trained on small images works best near the size it saw, so by default the band ends at
    the largest training area (resolution level 9 ≈ that size) and starts at half the smallest."""
    if cfg.infer_pixels:
        try:
            lo, hi = (int(float(v)) for v in str(cfg.infer_pixels).split(","))
        except ValueError:
            raise UniK3DError(f"--infer-pixels {cfg.infer_pixels!r}: expected LOW,HIGH pixel counts") from None
        if not 0 < lo < hi:
            raise UniK3DError(f"--infer-pixels {cfg.infer_pixels}: need 0 < LOW < HIGH")
        return lo, hi
    areas = [h * w for h, w in parse_sizes(cfg.size)]
    return min(areas) // 2, max(areas)


def build_model(cfg: TrainConfig) -> tuple[UniK3D, str]:
    """The network to train (on CPU) and a description of where its weights came from."""
    if cfg.init:
        from model.weights import load_checkpoint
        ckpt = load_checkpoint(cfg.init)
        arch = ckpt.arch
        if cfg.infer_pixels:
            # Fine-tuning at another resolution: the band must follow, or inference would run the
            # network at the old size it no longer works best at.
            arch = replace(arch, pixels_bounds=inference_pixels(cfg))
        net = UniK3D(arch)
        net.load_state_dict({k: v.float() for k, v in ckpt.state_dict.items()}, strict=True)
        source = ckpt.source
    else:
        arch = parse_arch(cfg.arch)
        net = UniK3D(replace(arch, pixels_bounds=inference_pixels(cfg)))
        init_weights(net, cfg.seed)
        source = f"random init ({cfg.arch}, seed {cfg.seed})"
    set_trainable(net, cfg.freeze_encoder_norm)
    return net, source


def set_trainable(net: UniK3D, freeze_encoder_norm: bool) -> None:
    for p in net.parameters():
        p.requires_grad_(True)
    net.pixel_decoder.level_embeds.requires_grad_(False)
    if freeze_encoder_norm:
        for m in net.pixel_encoder.modules():
            if isinstance(m, nn.LayerNorm):
                for p in m.parameters():
                    p.requires_grad_(False)


def param_groups(net: UniK3D, cfg: TrainConfig) -> list[dict]:
    """Encoder / decoder groups with their own lr; no weight decay on 1-D tensors (norms,
    biases, gains) or on the token/positional embeddings."""
    groups = {(enc, decay): [] for enc in (True, False) for decay in (True, False)}
    no_decay_names = ("pos_embed", "cls_token", "register_tokens", "mask_token", "latents_pos")
    for name, p in net.named_parameters():
        if not p.requires_grad:
            continue
        enc = name.startswith("pixel_encoder.")
        decay = p.dim() > 1 and not any(n in name for n in no_decay_names)
        groups[(enc, decay)].append(p)
    out = []
    for (enc, decay), params in groups.items():
        if params:
            lr = cfg.encoder_lr if enc else cfg.lr
            out.append({"params": params, "lr": lr, "base_lr": lr,
                        "weight_decay": cfg.weight_decay if decay else 0.0,
                        "name": ("encoder" if enc else "decoder") + ("" if decay else "_no_decay")})
    return out


def lr_factor(step: int, total: int, warmup: int, base: float, final: float) -> float:
    """Linear warm-up to `base`, then cosine down to `final` (both absolute) at `total`."""
    final = min(final, base)
    if warmup > 0 and step < warmup:
        return base * (step + 1) / warmup
    span = max(1, total - warmup)
    t = min(1.0, (step - warmup) / span)
    return final + 0.5 * (base - final) * (1.0 + math.cos(math.pi * t))


# ---------------------------------------------------------------------------- checkpoints

def checkpoint_config(net: UniK3D, cfg: TrainConfig, step: int, source: str, extra: dict | None = None) -> dict:
    from model.weights import config_for
    config = config_for(net.arch)
    config["training"] = {"step": step, "steps": cfg.steps, "init": source, "data": list(cfg.data),
                          "size": cfg.size, "batch": cfg.batch, "ema": cfg.ema if not cfg.save_raw else 0.0,
                          **(extra or {})}
    if cfg.demo:
        config["demo"] = True
    return config


def save(out: Path, net: UniK3D, ema: EMA | None, opt: torch.optim.Optimizer, step: int,
         cfg: TrainConfig, batcher: Batcher | Prefetcher, source: str, extra: dict | None = None) -> None:
    from model.weights import write_checkpoint
    weights = ema.weights(net) if ema is not None and not cfg.save_raw else net.state_dict()
    if cfg.save_fp16:
        weights = {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}
    write_checkpoint(weights, out, net.arch, checkpoint_config(net, cfg, step, source, extra))
    state = {"step": step, "model": {k: v.detach().cpu() for k, v in net.state_dict().items()},
             "optimizer": opt.state_dict(), "ema": ema.state_dict() if ema is not None else None,
             "config": json.dumps(cfg.to_dict()), "arch": json.dumps(dataclasses.asdict(net.arch), default=list),
             "data_rng": batcher.state(), "torch_rng": torch.get_rng_state(), "source": source}
    fd, tmp = tempfile.mkstemp(prefix=".train_state.", suffix=".tmp", dir=out)
    os.close(fd)
    try:
        torch.save(state, tmp)
        os.replace(tmp, out / STATE_FILE)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_state(out: Path) -> dict:
    path = out / STATE_FILE
    if not path.is_file():
        raise UniK3DError(f"{path}: nothing to resume (no training state in {out})")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise UniK3DError(f"{path}: unreadable training state ({str(exc).splitlines()[0][:200]})") from None


def _arch_from_state(state: dict) -> Arch:
    d = json.loads(state["arch"])
    d.pop("extra", None)
    for k in ("output_idx", "pixels_bounds", "ratio_bounds"):
        d[k] = tuple(d[k])
    return Arch(**d)


# ------------------------------------------------------------------------------- training

def _fmt_time(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _device(name: str) -> torch.device:
    from model.predictor import resolve_device
    dev = resolve_device(name)
    if dev.type == "mps":
        raise UniK3DError("training on MPS is not supported here (use cpu or cuda)")
    return dev


def _radians(deg: float | None) -> float | None:
    return None if deg is None else math.radians(deg)


def _accumulate(net: UniK3D, batches: Batcher | Prefetcher, device: torch.device, amp, p_gt: float,
                cfg: TrainConfig) -> tuple[dict[str, torch.Tensor], bool]:
    """Forward + backward of `cfg.accum` batches (gradients summed, each loss / accum).
    Returns the mean loss terms and whether every loss was finite (nothing is backpropagated
    after a non-finite one)."""
    total: dict[str, torch.Tensor] = {}
    for _ in range(cfg.accum):
        batch = {k: v.to(device, non_blocking=True) for k, v in batches.next().items()}
        use_gt = torch.rand(cfg.batch) < p_gt
        with amp:
            pred = forward_train(net, batch["image"], batch["rays"], use_gt, cfg.detach_rays, cfg.token_grad)
        pred = {k: v.float() for k, v in pred.items()}
        terms = losses.total_loss(pred, batch["rays"], batch["distance"], batch["mask"],
                                  cfg.loss_weights, cfg.quantile, fov_max=_radians(cfg.fov_max_deg),
                                  camera_max=_radians(cfg.camera_max_deg))
        for k, v in terms.items():
            total[k] = total.get(k, 0.0) + v.detach() / cfg.accum
        if not bool(torch.isfinite(terms["loss"])):
            return terms, False
        (terms["loss"] / cfg.accum).backward()
    return total, True


def validation_examples(samples: SampleSet, sizes: Sequence[tuple[int, int]], seed: int = 0) -> list[dict]:
    """Each held-out sample once, whole (no zoom, flip or colour change) at the training size of
    its aspect bucket; the same examples at every evaluation."""
    from .train_data import bucket_of, make_example
    rng = np.random.default_rng(seed)
    return [{k: v[None] for k, v in make_example(samples[i], sizes[bucket_of(a, sizes)], rng).items()}
            for i, a in enumerate(samples.aspects)]


@torch.no_grad()
def validate(net: UniK3D, ema: EMA | None, examples: list[dict], device: torch.device,
             cfg: TrainConfig) -> dict[str, float]:
    """Mean loss terms on the held-out examples, with the weights that would be written (EMA
    unless --save-raw), conditioned on predicted rays as at inference."""
    scored = net
    if ema is not None and not cfg.save_raw:
        scored = copy.deepcopy(net)
        scored.load_state_dict({k: v.to(device) for k, v in ema.weights(net).items()})
    was_training = scored.training
    scored.eval()
    sums: dict[str, float] = {}
    for ex in examples:
        batch = {k: v.to(device) for k, v in ex.items()}
        pred = forward_train(scored, batch["image"])
        terms = losses.total_loss({k: v.float() for k, v in pred.items()}, batch["rays"], batch["distance"],
                                  batch["mask"], cfg.loss_weights, cfg.quantile, fov_max=_radians(cfg.fov_max_deg),
                                  camera_max=_radians(cfg.camera_max_deg))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + float(v) / len(examples)
    if scored is net and was_training:
        net.train()
    return sums


def train(cfg: TrainConfig, samples: SampleSet | None = None, resume: bool = False,
          log: Callable[[str], None] = print, state: dict | None = None) -> dict:
    """Run (or continue) a training; returns {"step", "history": [per-logged-step terms], ...}.
    With `resume`, the run continues from OUT/train_state.pt (or from `state`, already read)."""
    if not cfg.out:
        raise UniK3DError("--out: an output folder is needed")
    out = Path(cfg.out)
    if not resume:
        state = None
    elif state is None:
        state = read_state(out)
    threads_before = torch.get_num_threads()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    try:
        return _train(cfg, samples, state, out, log)
    finally:
        torch.set_num_threads(threads_before)


def _train(cfg: TrainConfig, samples: SampleSet | None, state: dict | None, out: Path,
           log: Callable[[str], None]) -> dict:
    device = _device(cfg.device)
    if cfg.steps < 1 or cfg.batch < 1 or cfg.accum < 1:
        raise UniK3DError(f"--steps {cfg.steps} / --batch {cfg.batch} / --accum {cfg.accum}: "
                          "must be at least 1")
    sizes = parse_sizes(cfg.size)
    if samples is None:
        if not cfg.data:
            raise UniK3DError("--data: at least one dataset folder is needed")
        samples = scan_folders(cfg.data, cfg.cache, cfg.groups)
    if samples.max_side is None:
        # Twice the largest training side leaves room for the zoom crops.
        samples.max_side = 2 * max(max(hw) for hw in sizes)
    torch.manual_seed(cfg.seed)
    if state is not None:
        net = UniK3D(_arch_from_state(state))
        net.load_state_dict(state["model"], strict=True)
        set_trainable(net, cfg.freeze_encoder_norm)
        source = state.get("source", "resumed")
    else:
        net, source = build_model(cfg)
    net.to(device).train()
    opt = torch.optim.AdamW(param_groups(net, cfg), betas=(0.9, 0.999))
    ema = EMA(net, cfg.ema) if cfg.ema > 0 else None
    aug = Augment(tuple(cfg.zoom), cfg.full_view, cfg.hflip, cfg.jitter, cfg.gamma, cfg.grayscale)
    batcher = Batcher(samples, sizes, cfg.batch, aug, seed=cfg.seed, mix=cfg.mix_aspects)
    step = 0
    if state is not None:
        # The saved optimizer state brings back the old run's rates; the learning rates of
        # this run's settings (the command line may have changed them) win.
        rates = [g["base_lr"] for g in opt.param_groups]
        opt.load_state_dict(state["optimizer"])
        for g, lr in zip(opt.param_groups, rates):
            g["base_lr"] = lr
        if ema is not None and state.get("ema") is not None:
            ema.load_state_dict(state["ema"])
        batcher.set_state(state["data_rng"])
        torch.set_rng_state(state["torch_rng"])
        step = int(state["step"])
        log(f"resuming from step {step} of {cfg.steps} ({out / STATE_FILE})")
    out.mkdir(parents=True, exist_ok=True)
    depth = cfg.prefetch if cfg.prefetch is not None else (2 if device.type == "cuda" else 0)
    source_of_batches = Prefetcher(batcher, depth) if depth > 0 else batcher
    tau = cfg.steps / 2 if cfg.gt_tau is None else cfg.gt_tau
    amp = torch.autocast(device_type="cuda", dtype=torch.bfloat16) if cfg.amp and device.type == "cuda" \
        else nullcontext()
    n_params = sum(p.numel() for p in net.parameters() if p.requires_grad)
    log(f"training {net.arch.name} ({n_params / 1e6:.2f} M trainable) from {source} on {device}: "
        f"{len(samples)} samples, sizes {cfg.size}, batch {cfg.batch}"
        f"{f' x {cfg.accum} accumulated' if cfg.accum > 1 else ''}, steps {step}->{cfg.steps}")
    val_examples = []
    if cfg.val:
        held_out = scan_folders(cfg.val, cfg.cache)
        held_out.max_side = samples.max_side
        val_examples = validation_examples(held_out, sizes)
    if val_examples:
        log(f"validation: {len(val_examples)} held-out samples every {cfg.val_every} steps")
    history: list[dict] = []
    val_history: list[dict] = []
    window_t, window_steps, t_start = time.perf_counter(), 0, time.perf_counter()
    sums: dict[str, float] = {}
    last: dict[str, float] = {}
    log_file = open(out / LOG_FILE, "a" if state is not None else "w", encoding="utf-8")
    trainable = [p for p in net.parameters() if p.requires_grad]
    skipped = 0
    try:
        stop_at = min(cfg.steps, cfg.stop_at) if cfg.stop_at else cfg.steps
        while step < stop_at:
            if cfg.time_limit and time.perf_counter() - t_start > cfg.time_limit:
                log(f"time limit of {cfg.time_limit:.0f} s reached at step {step}; continue with --resume")
                break
            for g in opt.param_groups:
                g["lr"] = lr_factor(step, cfg.steps, cfg.warmup, g["base_lr"], cfg.final_lr)
            p_gt = gt_probability(step, tau)
            opt.zero_grad(set_to_none=True)
            terms, finite = _accumulate(net, source_of_batches, device, amp, p_gt, cfg)
            if finite:
                grad_norm = torch.nn.utils.clip_grad_norm_(
                    trainable, cfg.clip if cfg.clip > 0 else float("inf"))
                finite = bool(torch.isfinite(grad_norm))
            if not finite:
                # An occasional overflow (bf16, a degenerate crop) skips the update; a run of
                # them means the settings are wrong.
                skipped += 1
                log(f"step {step}: non-finite loss or gradient "
                    f"({ {k: round(float(v.detach()), 4) for k, v in terms.items()} }), update skipped")
                if skipped >= MAX_SKIPS:
                    raise UniK3DError(f"step {step}: {MAX_SKIPS} non-finite updates in a row; lower --lr "
                                      "or check the data")
                continue
            skipped = 0
            opt.step()
            if ema is not None:
                ema.update(net)
            step += 1
            window_steps += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            if step % cfg.log_every == 0 or step in (1, stop_at):
                now = time.perf_counter()
                rate = window_steps / max(1e-9, now - window_t)
                last = {k: v / window_steps for k, v in sums.items()}
                entry = {"step": step, **last, "lr": opt.param_groups[0]["lr"], "p_gt": p_gt,
                         "grad_norm": float(grad_norm), "steps_per_s": rate,
                         "elapsed_s": now - t_start}
                history.append(entry)
                log_file.write(json.dumps(entry) + "\n")
                log_file.flush()
                fov = f" fov {last['fov']:.4f}" if "fov" in last else ""
                log(f"step {step}/{cfg.steps}  loss {last['loss']:.4f} (depth {last['depth']:.4f} "
                    f"camera {last['camera']:.4f} conf {last['confidence']:.4f}{fov})  "
                    f"lr {entry['lr']:.2e}  p_gt {p_gt:.2f}  {rate:.2f} steps/s  "
                    f"ETA {_fmt_time((cfg.steps - step) / max(rate, 1e-9))}")
                sums, window_steps, window_t = {}, 0, now
            if val_examples and (step % cfg.val_every == 0 or step == stop_at):
                v = validate(net, ema, val_examples, device, cfg)
                val_history.append({"step": step, **v})
                log_file.write(json.dumps({"step": step, "val": v}) + "\n")
                log_file.flush()
                log(f"step {step}/{cfg.steps}  validation loss {v['loss']:.4f} (depth {v['depth']:.4f} "
                    f"camera {v['camera']:.4f} conf {v['confidence']:.4f})")
            if step % cfg.save_every == 0 and step < cfg.steps:
                save(out, net, ema, opt, step, cfg, source_of_batches, source)
        extra = {"final_loss": last, "seconds": time.perf_counter() - t_start}
        if val_history:
            extra["validation"] = val_history[-1]
        save(out, net, ema, opt, step, cfg, source_of_batches, source, extra)
    except KeyboardInterrupt:
        if step > 0:
            save(out, net, ema, opt, step, cfg, source_of_batches, source)
            log(f"interrupted: saved step {step} to {out}; continue with --resume")
        raise
    finally:
        log_file.close()
        if isinstance(source_of_batches, Prefetcher):
            source_of_batches.close()
    log(f"wrote {out / 'model.safetensors'} (step {step}); load it with model.load({str(out)!r})")
    return {"step": step, "history": history, "validation": val_history, "out": str(out)}


# ------------------------------------------------------------------------------------ CLI

def add_arguments(parser: argparse.ArgumentParser, defaults: TrainConfig) -> None:
    """Options shared by `training.train` and `training.finetune`; every default is None so that a
    resumed run only changes what the command line names."""
    a = parser.add_argument
    a("--data", nargs="+", help="dataset folder(s): synthetic (ID.png + ID.npz) or docs/FINETUNE.md layout")
    a("--out", required=True, help="output folder (config.json, model.safetensors, train_state.pt)")
    a("--resume", action="store_true", help="continue from OUT/train_state.pt")
    a("--val", nargs="+", help="held-out folder(s) whose loss is printed every --val-every steps")
    a("--val-every", type=int, help=f"steps between validations (default {defaults.val_every})")
    a("--groups", type=lambda t: [g.strip() for g in t.split(",") if g.strip()],
      help="synthetic sets only: camera groups to train on, e.g. pinhole,fisheye")
    a("--steps", type=int, help=f"total optimizer steps (default {defaults.steps})")
    a("--batch", type=int, help=f"batch size (default {defaults.batch})")
    a("--accum", type=int, help="batches accumulated per optimizer step (default 1; official 4)")
    a("--size", help=f"training size(s) WIDTHxHEIGHT, comma-separated, multiples of 14 (default {defaults.size})")
    a("--lr", type=float, help=f"decoder learning rate (default {defaults.lr})")
    a("--encoder-lr", type=float, help=f"encoder learning rate (default {defaults.encoder_lr})")
    a("--final-lr", type=float, help=f"learning rate at the end of the cosine (default {defaults.final_lr})")
    a("--warmup", type=int, help=f"linear warm-up steps (default {defaults.warmup})")
    a("--weight-decay", type=float, help=f"AdamW weight decay (default {defaults.weight_decay})")
    a("--clip", type=float, help=f"gradient-norm clip, 0 = off (default {defaults.clip})")
    a("--ema", type=float, help=f"EMA decay, 0 = off (default {defaults.ema})")
    a("--save-raw", action="store_const", const=True, help="write the raw weights, not the EMA")
    a("--save-fp16", action="store_const", const=True,
      help="write model.safetensors in float16 (half the size; training state stays fp32)")
    a("--no-detach-rays", dest="detach_rays", action="store_const", const=False,
      help="let the radial module's gradient reach the predicted rays")
    a("--fov-weight", type=float, help="weight of the auxiliary FoV term (not in the paper; default 0 = off)")
    a("--fov-max-deg", type=float, help="the FoV term leaves out samples wider than this (e.g. 350 to leave "
      "panoramas to the ray loss); default: none left out")
    a("--camera-max-deg", type=float, help="samples wider than this get no camera loss (ray and FoV terms; "
      "e.g. 350: panoramas train distances only); default: none left out")
    a("--token-grad", type=float, help=f"gradient scale into the class tokens (default {defaults.token_grad})")
    a("--gt-tau", type=float, help="GT-ray curriculum p = 1 - tanh(step/tau); 0 = off (default steps/2)")
    a("--freeze-encoder-norm", dest="freeze_encoder_norm", action="store_const", const=True,
      help="freeze the encoder LayerNorms (as the official runs)")
    a("--train-encoder-norm", dest="freeze_encoder_norm", action="store_const", const=False)
    a("--prefetch", type=int, help="batches prepared ahead in a background thread (default 2 on CUDA, 0 on CPU)")
    a("--device", help=f"cpu or cuda (default {defaults.device})")
    a("--amp", action="store_const", const=True, help="bf16 autocast (CUDA only)")
    a("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    a("--seed", type=int, help=f"seed for init and data order (default {defaults.seed})")
    a("--log-every", type=int, help=f"steps between progress lines (default {defaults.log_every})")
    a("--save-every", type=int, help=f"steps between checkpoints (default {defaults.save_every})")
    a("--mix-aspects", type=float, help="fraction of batches drawn from all samples and cropped to one "
      "training shape, so the shape does not give the camera away (default 0)")
    a("--no-hflip", dest="hflip", action="store_const", const=0.0, help="no horizontal flips")
    a("--no-photometric", dest="photometric", action="store_const", const=False,
      help="no colour jitter / gamma / grayscale")
    a("--infer-pixels", help="LOW,HIGH pixel band for inference written to config.json (default: "
      "from scratch, half the smallest to the largest training area; with --init, the init's band)")
    a("--stop-at", type=int, help="save and stop at this step (continue later with --resume)")
    a("--time-limit", type=float, help="save and stop after this many seconds (continue with --resume)")
    a("--demo", action="store_const", const=True, help="mark the written config.json as a demo model")


def config_from_args(args: argparse.Namespace, defaults: TrainConfig) -> tuple[TrainConfig, dict | None]:
    """The run's settings: defaults < the saved settings (with --resume) < the command line.
    Returns them and the training state read for --resume (None otherwise)."""
    given = {k: v for k, v in vars(args).items() if v is not None}
    resume = bool(given.pop("resume", False))
    photometric = given.pop("photometric", True)
    fov_weight = given.pop("fov_weight", None)
    base = defaults.to_dict()
    state = None
    if resume:
        state = read_state(Path(args.out))
        base.update(json.loads(state["config"]))
    base.update(given)
    if fov_weight is not None:
        base["loss_weights"] = {**base["loss_weights"], "fov": fov_weight}
    if photometric is False:
        base.update(jitter=0.0, gamma=0.0, grayscale=0.0)
    return TrainConfig.from_dict(base), state


def run_cli(argv: Sequence[str] | None, defaults: TrainConfig, prog: str, description: str,
            extra: Callable[[argparse.ArgumentParser], None] | None = None,
            adjust: Callable[[argparse.Namespace, TrainConfig], TrainConfig] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser, defaults)
    if extra:
        extra(parser)
    args = parser.parse_args(argv)
    try:
        cfg, state = config_from_args(args, defaults)
        if adjust:
            cfg = adjust(args, cfg)
        train(cfg, resume=state is not None, log=lambda s: print(s, flush=True), state=state)
    except UniK3DError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    def extra(parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--arch", help=f"architecture to train from scratch: {', '.join(ARCHS)} (default vitt)")
        parser.add_argument("--init", help="start from these weights instead of a random init")

    return run_cli(argv, TrainConfig(), "python -m training.train",
                   "Train UniK3D with the paper's losses on dataset folders.", extra)


if __name__ == "__main__":
    sys.exit(main())
