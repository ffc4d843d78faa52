"""Inference precision: "exact" (fp32 everywhere, the default) or "fast" (reduced precision where
the hardware runs it natively).

fast means: bf16 autocast on CPUs with native bf16 arithmetic (AMX or AVX-512-BF16), fp16 autocast
on CUDA (what the official `infer` does), fp16 autocast on MPS. Elsewhere bf16 would be emulated
and slower than fp32, so fast falls back to exact and says so in one line. In every case the SH
ray field, the camera head and the final geometry stay fp32 (see `fp32_region`). On an
AVX-512-BF16 CPU without AMX, fast mode also runs its attention and linear layers on kernels built
on oneDNN's bf16 matrix multiplies (model/kernels.py).
"""
from __future__ import annotations

import sys
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Callable, ContextManager

import torch

from .kernels import onednn_bf16
from .errors import UniK3DError

PRECISIONS = ("exact", "fast")
DEFAULT = "exact"


def check_precision(value: object) -> str:
    """"exact" or "fast" (None means the default), else a one-line UniK3DError."""
    if value is None:
        return DEFAULT
    if not isinstance(value, str) or value.strip().lower() not in PRECISIONS:
        raise UniK3DError(f"precision {value!r} is not one of {', '.join(PRECISIONS)}")
    return value.strip().lower()


def _cpuinfo_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def native_cpu_bf16() -> str | None:
    """The CPU's native bf16 feature ("AMX-BF16" or "AVX512-BF16"), or None.

    Asks torch's own CPU feature query (cpuinfo, every OS) and, on Linux, the kernel's flags.
    `torch.ops.mkldnn._is_mkldnn_bf16_supported()` is not used: it also says yes where oneDNN
    merely emulates bf16 (it does on a plain AVX2 CPU)."""
    flags = _cpuinfo_flags()
    probe = getattr(torch, "cpu", None)

    def ask(name: str) -> bool:
        fn = getattr(probe, name, None)
        try:
            return bool(fn()) if callable(fn) else False
        except RuntimeError:
            return False
    # AMX tiles come with AMX-BF16 on every CPU that has them (Sapphire Rapids and later).
    if "amx_bf16" in flags or ask("_is_amx_tile_supported"):
        return "AMX-BF16"
    if "avx512_bf16" in flags or ask("_is_avx512_bf16_supported"):
        return "AVX512-BF16"
    return None


def _mps_fp16_autocast() -> bool:
    try:
        with torch.autocast(device_type="mps", dtype=torch.float16):
            pass
    except (RuntimeError, ValueError, AssertionError):
        return False
    return True


@dataclass(frozen=True)
class Plan:
    """What a predictor runs with: `requested` by the caller, `effective` after the hardware
    check, the autocast dtype (None for exact), a one-line `note` when fast fell back, and the
    kernels: "torch" (torch's own) or "onednn-bf16" (model/kernels.py: blocked attention and
    prepacked linear layers, bf16 on the CPU)."""
    requested: str
    effective: str
    dtype: torch.dtype | None
    device_type: str
    note: str = ""
    kernels: str = "torch"

    def autocast(self) -> ContextManager:
        if self.dtype is None:
            # cuDNN convolutions default to TF32 (10-bit mantissa) for fp32 tensors: exact means
            # IEEE fp32 there too.
            return ieee_fp32() if self.device_type == "cuda" else nullcontext()
        return _fast(self.device_type, self.dtype, self.kernels == "onednn-bf16")


def tf32_switches() -> list[tuple[object, str, object]]:
    """(holder, attribute, value meaning IEEE fp32) for the CUDA matmul and cuDNN convolution
    precision: torch's fp32_precision settings where this build has them, else allow_tf32."""
    cudnn_conv = getattr(torch.backends.cudnn, "conv", None)
    matmul = torch.backends.cuda.matmul
    out = []
    for holder, legacy in ((cudnn_conv, torch.backends.cudnn), (matmul, matmul)):
        if holder is not None and isinstance(getattr(holder, "fp32_precision", None), str):
            out.append((holder, "fp32_precision", "ieee"))
        else:
            out.append((legacy, "allow_tf32", False))
    return out


@contextmanager
def _fast(device_type: str, dtype: torch.dtype, onednn: bool):
    with torch.autocast(device_type=device_type, dtype=dtype), onednn_bf16(onednn):
        yield


@contextmanager
def ieee_fp32():
    """CUDA matmuls and convolutions in IEEE fp32 inside; the previous settings restored after."""
    switches = tf32_switches()
    saved = [getattr(holder, name) for holder, name, _ in switches]
    try:
        for holder, name, value in switches:
            setattr(holder, name, value)
        yield
    finally:
        for (holder, name, _), value in zip(switches, saved):
            setattr(holder, name, value)


def plan(device: torch.device, precision: object = DEFAULT,
         cpu_bf16: Callable[[], str | None] | None = None) -> Plan:
    """The precision `device` really runs for `precision`. `cpu_bf16` replaces the CPU feature
    query (tests simulate a CPU with or without native bf16)."""
    wanted = check_precision(precision)
    kind = torch.device(device).type
    if wanted == "exact":
        return Plan("exact", "exact", None, kind)
    if kind == "cuda":
        return Plan("fast", "fast", torch.float16, kind)
    if kind == "mps":
        if _mps_fp16_autocast():
            return Plan("fast", "fast", torch.float16, kind)
        return Plan("fast", "exact", None, kind,
                    "fast precision: this torch build has no fp16 autocast on MPS; running exact (fp32)")
    if kind == "cpu":
        feature = (cpu_bf16 or native_cpu_bf16)()
        if feature:
            # Without AMX, torch's flash kernel multiplies its bf16 tiles more slowly than its
            # fp32 ones (measured on an AVX512-BF16 EPYC), while oneDNN's batched bf16 matmul
            # reaches the CPU's bf16 GEMM rate: blocked attention (model/attention.py), and linear
            # layers whose weights are packed once (model/packed.py). With AMX the flash kernel
            # multiplies on the AMX tiles (oneDNN brgemm) and keeps its scores in cache, whereas
            # the blocked kernel writes every block's scores and probabilities out and reads them
            # back; neither kernel has been measured on AMX here, so AMX keeps torch's kernels,
            # the fast path it had before.
            kernels = "torch" if feature == "AMX-BF16" else "onednn-bf16"
            return Plan("fast", "fast", torch.bfloat16, kind, kernels=kernels)
        return Plan("fast", "exact", None, kind,
                    "fast precision: this CPU has no native bf16 (AMX or AVX-512-BF16), where bf16 "
                    "would be slower than fp32; running exact (fp32)")
    return Plan("fast", "exact", None, kind, f"fast precision: not available on {kind}; running exact")


def autocast_off(x: torch.Tensor) -> ContextManager:
    """Autocast off on x's device: the code inside runs in the dtype of its inputs."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.autocast(device_type=x.device.type, enabled=False)
    return nullcontext()


def fp32_region(x: torch.Tensor) -> ContextManager:
    """Autocast off on x's device, for code whose inputs are fp32: it then runs in fp32."""
    return autocast_off(x)


def bf16_autocast(x: torch.Tensor) -> bool:
    """Whether a bf16 autocast is on for x's device (fast mode on a CPU)."""
    kind = x.device.type
    return torch.is_autocast_enabled(kind) and torch.get_autocast_dtype(kind) == torch.bfloat16


def report(note: str) -> None:
    """A fallback note on stderr (stdout is the worker's protocol stream)."""
    if note:
        sys.stderr.write(f"note: {note}\n")
