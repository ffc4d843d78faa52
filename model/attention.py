"""Multi-head attention, softmax(q kᵀ / √d) v, for the encoder and the decoder.

By default this is torch's `scaled_dot_product_attention` (exact mode always uses it). Inside
`kernels.onednn_bf16()` (fast mode on a CPU whose bf16 arithmetic is AVX512-BF16, see
model/precision.py), bf16 CPU inputs take the fused kernel compiled for this CPU
(model/fused_attention.py: scores, softmax and the product with the values in one pass over the
keys) where llvmlite is installed and the call is large enough to repay compiling it, and
`blocked_attention` otherwise: torch's CPU flash kernel
multiplies its small bf16 tiles much more slowly than oneDNN's batched bf16 matmul does on such a
CPU (on the 2-core AVX512-BF16 EPYC this was measured on it was slower in bf16 than in fp32),
so the scores are formed a block of queries at a time by `baddbmm` / `bmm`, which go through
oneDNN at the CPU's bf16 GEMM rate. The softmax of each block is exact over all keys (no running
max is needed: a block holds whole rows), computed in fp32 by torch's softmax kernel.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from . import fused_attention
from .kernels import onednn_bf16_on

# Score elements (heads x queries x keys) per block: 2^22 bf16 values (8 MiB, a quarter of the
# test CPU's L3). The softmax overwrites the scores with the probabilities: one buffer instead of
# two stays in cache (about a tenth less time per layer, measured on one thread).
BLOCK_ELEMENTS = 1 << 22

_softmax_out = torch.ops.aten._softmax.out

# How the blocked kernel shows in torch.profiler (bench/bench_model.py adds its time up).
BLOCKED_LABEL = "unik3d::blocked_attention"


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax(q kᵀ / √d) v for (B, H, N, d) queries and (B, H, M, d) keys and values, with the
    heads merged token-major: (B, N, H·dv), ready for the output projection."""
    b, h, n, _ = q.shape
    if (onednn_bf16_on() and q.device.type == "cpu" and q.dtype == k.dtype == v.dtype == torch.bfloat16
            and n and k.shape[-2]):
        if fused_attention.suits(q, k, v):
            with torch.profiler.record_function(fused_attention.LABEL):
                return fused_attention.attend(q, k, v)
        with torch.profiler.record_function(BLOCKED_LABEL):
            return blocked_attention(q, k, v)
    return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, h * v.shape[-1])


def split_rows(heads: int, queries: int, keys: int, budget: int = BLOCK_ELEMENTS) -> tuple[int, int]:
    """(blocks, rows): the fewest blocks of queries whose scores fit `budget` elements, and the
    rows each then holds (evenly spread, so the last block is padded by fewer than `blocks` rows)."""
    most = max(16, budget // max(1, heads * keys))
    blocks = math.ceil(queries / most)
    return blocks, math.ceil(queries / blocks)


def blocked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                      rows: int | None = None) -> torch.Tensor:
    """softmax(q kᵀ / √d) v a block of `rows` queries at a time (default `split_rows`), as
    (B, N, H·dv) like `attend`.

    Each product accumulates in fp32 inside oneDNN and is stored in q's dtype; the softmax reads
    those scores, works in fp32 and writes the probabilities over them in q's dtype (as the flash kernel
    does before its second product). The queries and outputs are laid out block-major once, so
    every matrix multiply sees contiguous operands (torch copies any other layout before handing
    it to oneDNN, every call)."""
    b, h, n, d = q.shape
    m, dv = k.shape[2], v.shape[3]
    bh = b * h
    if rows is None:
        blocks, rows = split_rows(bh, n, m)
    else:
        blocks = math.ceil(n / rows)
    full, tail = divmod(n, rows)
    qb = q.new_empty(blocks, bh, rows, d)
    q5 = qb.view(blocks, b, h, rows, d)
    q5[:full].copy_(q[:, :, :full * rows].view(b, h, full, rows, d).permute(2, 0, 1, 3, 4))
    if tail:                                           # the last block, padded with zeros
        q5[full, :, :, :tail].copy_(q[:, :, full * rows:])
        q5[full, :, :, tail:].zero_()
    # Contiguous once here (with B = 1 a reshape of the heads' strided views is still a view).
    k_t = k.reshape(bh, m, d).contiguous().transpose(1, 2)
    v3 = v.reshape(bh, m, dv).contiguous()
    ob = q.new_empty(blocks, bh, rows, dv)
    scores = q.new_empty(bh, rows, m)
    scale = d ** -0.5
    for i in range(blocks):
        torch.baddbmm(scores, qb[i], k_t, beta=0.0, alpha=scale, out=scores)
        _softmax_out(scores, -1, False, out=scores)     # row by row: safe in place
        torch.bmm(scores, v3, out=ob[i])
    # (blocks, B, H, rows, dv) -> (B, blocks·rows, H·dv), the padding rows dropped.
    out = ob.view(blocks, b, h, rows, dv).permute(1, 0, 3, 2, 4).reshape(b, blocks * rows, h * dv)
    return out[:, :n]
