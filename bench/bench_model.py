"""Speed benchmark: ViT-S, 640x480 input, resolution level 9, 2 torch threads, CPU, exact and fast.

Everything runs in ONE process, so that the two precisions share the machine's state: the model
is loaded once, each precision gets one warm-up predict (its first-call cost: oneDNN builds its
bf16 kernels there), then `--pairs` exact/fast pairs are timed back to back (the order swapped
every other pair) and the medians and the median of the per-pair ratios are printed. Other
processes sharing the cores inflate single timings by a lot; interleaved pairs see the same load.

After the timed pairs, one profiled predict per precision says where the time goes: attention,
linear layers (and the decoder's patch deconvolutions, which are matrix multiplies) and
convolutions, each against the work it does (GFLOP counted once, on the exact run: the same
arithmetic in both precisions) and against what a plain 2048x2048 matrix multiply reaches on this
CPU in fp32 and in bf16, measured in this process before and after the pairs. The fixture weights
are written by another process, so their generation never counts. Only figures measured here and
now are printed, with the date, the CPU's flags and the load average while it ran.

    python bench/bench_model.py [--pairs 7] [--weights model.safetensors] [--threads 2]
                                [--kernels auto|torch|onednn-bf16]

`--kernels torch` times fast mode with torch's own kernels (the AMX path), on any CPU. Where fast
mode's fused attention kernel (model/fused_attention.py) runs, a third variant, fast with the
blocked attention it replaces, is interleaved with the other two.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import resource
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fixture import fixture_weights  # noqa: E402  (bench/fixture.py, beside this script)

FLAGS = ("avx2", "avx512f", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16")

# What each kind of work is called in torch's FLOP counter and in its profiler. A kind's time is
# that of its outermost events (a linear layer's own casts and bias copies count as its time).
FLOP_OPS = {"attention": ("_scaled_dot_product_flash_attention_for_cpu",),
            "linear": ("addmm", "mm"),
            "convolution": ("convolution",)}
PROFILE_OPS = {"attention": ("aten::scaled_dot_product_attention", "unik3d::blocked_attention",
                             "unik3d::fused_attention"),
               "linear": ("aten::linear", "aten::addmm", "aten::mm", "mkldnn::_linear_pointwise"),
               "convolution": ("aten::conv2d", "aten::convolution")}


def work_gflop(pred, image) -> dict[str, float]:
    """GFLOP of one predict by kind (torch's FLOP counter, with a formula for the CPU flash
    attention kernel, which it does not count: 2·b·h·n_q·n_k·(d_qk + d_v))."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, register_flop_formula
    op = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu
    try:
        @register_flop_formula(op)
        def _attention(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
            b, h, n_q, d = query_shape
            return 2 * b * h * n_q * key_shape[-2] * (d + value_shape[-1])
    except RuntimeError:  # a newer torch counts it already
        pass
    with FlopCounterMode(display=False) as counter:
        pred.predict(image, resolution_level=9)
    counts = Counter()
    for name, flops in counter.get_flop_counts()["Global"].items():
        name = str(name).split(".")[-2 if str(name).count(".") > 1 else -1]
        kind = next((k for k, ops in FLOP_OPS.items() if name in ops), "other")
        counts[kind] += flops / 1e9
    return {"total": sum(counts.values()), **counts}


def profile_seconds(pred, image) -> dict[str, float]:
    """CPU seconds of one predict by kind, from torch.profiler (outermost events of each kind),
    and for the blocked attention kernel its matrix multiplies and softmax."""
    from torch.profiler import ProfilerActivity, profile
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        pred.predict(image, resolution_level=9)
        wall = time.perf_counter() - t0
    out = Counter({"profiled wall": wall})
    names = {name: kind for kind, ops in PROFILE_OPS.items() for name in ops}
    for ev in prof.events():
        kind = names.get(ev.name)
        parent, inside = ev.cpu_parent, None
        while parent is not None:
            inside = names.get(parent.name) or inside
            parent = parent.cpu_parent
        if kind and inside is None:
            out[kind] += ev.cpu_time_total / 1e6
        if inside == "attention" and ev.name in ("aten::baddbmm", "aten::bmm"):
            out["attention matmuls"] += ev.cpu_time_total / 1e6
        if inside == "attention" and ev.name == "aten::_softmax":
            out["attention softmax"] += ev.cpu_time_total / 1e6
    return dict(out)


def gemm_gflops(dtype_name: str, n: int = 2048, repeats: int = 5) -> float:
    """This CPU's n x n matrix-multiply rate in `dtype_name` at the current thread count (best
    of `repeats`: the rate the hardware reaches, other processes permitting)."""
    import torch
    dtype = getattr(torch, dtype_name)
    a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def cpu_description() -> tuple[str, str]:
    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    have = [f for f in FLAGS if f in flags] if flags else ["(no /proc/cpuinfo)"]
    lacks = [f for f in FLAGS if f not in flags] if flags else []
    return f"{name}, {os.cpu_count()} CPUs", "flags " + " ".join(have) + (
        f"; no {' '.join(lacks)}" if lacks else "")


def run(weights: str, pairs: int, threads: int, kernels: str = "auto") -> int:
    import numpy as np
    import torch
    torch.set_num_threads(threads)
    import model
    from model import precision

    cpu, flags = cpu_description()
    print(f"machine: {cpu}; {flags}; native bf16: {precision.native_cpu_bf16() or 'none'}")
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; torch {torch.__version__}, "
          f"{threads} threads, OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY', '(unset)')}")
    load = [os.getloadavg()[0]]
    rates = {"float32": [gemm_gflops("float32")], "bfloat16": [gemm_gflops("bfloat16")]}

    t0 = time.perf_counter()
    pred = model.load(weights, device="cpu")
    load_s = time.perf_counter() - t0
    plans = {"exact": precision.plan(pred.device, "exact"), "fast": precision.plan(pred.device, "fast")}
    if kernels != "auto" and plans["fast"].effective == "fast":
        plans["fast"] = dataclasses.replace(plans["fast"], kernels=kernels)
    if plans["fast"].note:
        print(f"note: {plans['fast'].note}")
    image = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)

    # Where fast mode's fused attention kernel (model/fused_attention.py) runs, fast also runs
    # without it (the blocked kernel over oneDNN), interleaved, to compare the two here.
    from model import fused_attention
    variants = {name: (plan, True) for name, plan in plans.items()}
    fused = plans["fast"].kernels == "onednn-bf16" and fused_attention.available(64, 64)
    if fused:
        variants["fast, blocked attention"] = (plans["fast"], False)
    elif plans["fast"].kernels == "onednn-bf16":
        print(f"fused attention: not used ({fused_attention.unavailable_reason()})")

    def use(name: str) -> None:
        pred.precision_plan, compiled = variants[name]
        fused_attention.set_enabled(compiled)

    first, rss = {}, {}
    for name in variants:
        use(name)
        t0 = time.perf_counter()
        out = pred.predict(image, resolution_level=9)
        first[name] = time.perf_counter() - t0
        rss[name] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9
    net = "x".join(str(int(v)) for v in out["net_hw"])

    times: dict[str, list[float]] = {name: [] for name in variants}
    for i in range(pairs):
        order = list(variants) if i % 2 == 0 else list(reversed(variants))
        for name in order:
            use(name)
            t0 = time.perf_counter()
            pred.predict(image, resolution_level=9)
            times[name].append(time.perf_counter() - t0)
        load.append(os.getloadavg()[0])
    rates["float32"].append(gemm_gflops("float32"))
    rates["bfloat16"].append(gemm_gflops("bfloat16"))

    use("exact")
    work = work_gflop(pred, image)
    spent = {}
    for name in variants:
        use(name)
        spent[name] = profile_seconds(pred, image)
    fused_attention.set_enabled(True)
    load.append(os.getloadavg()[0])
    fp32, bf16 = max(rates["float32"]), max(rates["bfloat16"])
    if fused:
        print(f"fused attention: compiled in {fused_attention.compile_seconds():.2f} s in all "
              "(llvmlite, once a process per head size)")

    print(f"\nViT-S 640x480, level 9 (net {net}); model load {load_s:.2f} s; load average "
          f"{min(load):.1f}-{max(load):.1f} on {os.cpu_count()} CPUs (above ~0.3 other work shared the cores)")
    print(f"GEMM 2048x2048 here: fp32 {fp32:.0f} GFLOP/s, bf16 {bf16:.0f} GFLOP/s ({bf16 / fp32:.1f}x; "
          f"best of 5, before and after the pairs: fp32 {', '.join(f'{r:.0f}' for r in rates['float32'])}, "
          f"bf16 {', '.join(f'{r:.0f}' for r in rates['bfloat16'])})")
    print(f"fast runs as {plans['fast'].effective}, kernels '{plans['fast'].kernels}'")
    for name in variants:
        runs = ", ".join(f"{t:.2f}" for t in times[name])
        print(f"\n{name}: wall median {np.median(times[name]):.3f} s, best {min(times[name]):.3f} s "
              f"({len(times[name])} runs: {runs})")
        print(f"  first predict {first[name]:.2f} s (after the model load; "
              + ("includes building oneDNN's bf16 kernels" if name == "fast" else "the warm-up")
              + f"); peak RSS so far {rss[name]:.2f} GB")
        s = spent[name]
        print(f"  profile of one predict ({s['profiled wall']:.2f} s wall, with the profiler on):")
        for kind in ("attention", "linear", "convolution"):
            sec, gf = s.get(kind, 0.0), work.get(kind, 0.0)
            rate = gf / sec if sec else float("nan")
            print(f"    {kind:12s} {sec:6.2f} s for {gf:5.0f} GFLOP: {rate:4.0f} GFLOP/s = "
                  f"{100 * rate / fp32:3.0f} % of fp32 GEMM, {100 * rate / bf16:3.0f} % of bf16 GEMM")
            if kind == "attention" and s.get("attention matmuls"):
                print(f"      of which matrix multiplies {s['attention matmuls']:.2f} s "
                      f"({100 * gf / s['attention matmuls'] / bf16:.0f} % of bf16 GEMM), "
                      f"softmax {s.get('attention softmax', 0.0):.2f} s")
        rest = s["profiled wall"] - sum(s.get(k, 0.0) for k in ("attention", "linear", "convolution"))
        print(f"    everything else {rest:.2f} s")
    print()
    for name in variants:
        if name == "exact":
            continue
        ratio = np.array(times[name]) / np.array(times["exact"])
        print(f"{name} / exact: {np.median(ratio):.3f} (median of {pairs} pairs; range "
              f"{ratio.min():.2f}-{ratio.max():.2f}); medians {np.median(times[name]):.3f} / "
              f"{np.median(times['exact']):.3f} s = {np.median(times[name]) / np.median(times['exact']):.3f}")
    print(f"work {work['total']:.0f} GFLOP a predict ("
          + ", ".join(f"{k} {v:.0f}" for k, v in sorted(work.items(), key=lambda kv: -kv[1])
                      if k != "total" and v >= 0.5) + ")")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", help="ViT-S checkpoint (default: the fixture weights, tests/fixture_weights.py)")
    ap.add_argument("--pairs", type=int, default=7, help="timed exact/fast pairs (default 7)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kernels", choices=("auto", "torch", "onednn-bf16"), default="auto",
                    help="fast mode's CPU kernels (default: what this CPU picks; model/precision.py)")
    args = ap.parse_args()
    if args.pairs < 1 or args.threads < 1:
        print("error: --pairs and --threads must be at least 1", file=sys.stderr)
        return 2
    # The worker's own default (model/threads.py), unless the caller set one; it must be set
    # before torch loads.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights or str(fixture_weights(Path(tmp) / "model.safetensors"))
        return run(weights, args.pairs, args.threads, args.kernels)


if __name__ == "__main__":
    sys.exit(main())
