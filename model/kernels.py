"""Which CPU kernels a bf16 fast-mode run uses: torch's own (SDPA, autocast linear layers), or,
inside `onednn_bf16()`, the ones built here for an AVX512-BF16 CPU: attention fused into one
kernel compiled for it (model/fused_attention.py; without llvmlite, blocked over oneDNN's bf16
matrix multiplies, model/attention.py) and linear layers with prepacked bf16 weights
(model/packed.py).
model/precision.py decides, by CPU feature, and enters this context with its autocast."""
from __future__ import annotations

from contextlib import contextmanager
from contextvars import ContextVar
from typing import Iterator

_ONEDNN_BF16 = ContextVar("unik3d_onednn_bf16_kernels", default=False)


@contextmanager
def onednn_bf16(enabled: bool = True) -> Iterator[None]:
    """Inside, bf16 CPU attention and linear layers use the oneDNN bf16 kernels (when `enabled`)."""
    token = _ONEDNN_BF16.set(enabled)
    try:
        yield
    finally:
        _ONEDNN_BF16.reset(token)


def onednn_bf16_on() -> bool:
    return _ONEDNN_BF16.get()
