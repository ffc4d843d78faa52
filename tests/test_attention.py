"""Attention kernels (model/attention.py): torch's SDPA everywhere, bit for bit, except inside fast
mode on an AVX512-BF16 CPU, where bf16 attention takes the fused kernel compiled for that CPU
(model/fused_attention.py) or, without llvmlite, is blocked over bf16 matrix multiplies; both
are checked here against fp64 references on the shapes the network gives them."""
from __future__ import annotations

import math
import sys
import zlib

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from model import attention as A  # noqa: E402
from model import fused_attention as FA  # noqa: E402
from model import precision as P  # noqa: E402
from model.kernels import onednn_bf16  # noqa: E402
from model.layers import split_heads  # noqa: E402

CPU = torch.device("cpu")


def _reference(q, k, v):
    """fp64 softmax(q kᵀ / √d) v with the heads merged, as `attend` returns it."""
    b, h, n, _ = q.shape
    y = F.scaled_dot_product_attention(q.double(), k.double(), v.double())
    return y.transpose(1, 2).reshape(b, n, h * v.shape[-1])


def _encoder_qkv(b, n, heads, d, gen, scale=1.0):
    """q, k, v as the encoder makes them: strided views of one (B, N, 3, H, d) projection."""
    qkv = scale * torch.randn(b, n, 3, heads, d, generator=gen)
    qkv = qkv.permute(2, 0, 3, 1, 4)
    return qkv[0], qkv[1], qkv[2]


def _decoder_qkv(b, n, m, heads, d, gen, scale=1.0):
    """Cross-attention as the decoder makes it: q from one token set (split_heads, plus a
    positional term), k and v strided views of a [all k | all v] projection of another."""
    q = split_heads(scale * torch.randn(b, n, heads * d, generator=gen), heads)
    q = q + split_heads(0.1 * torch.randn(b, n, heads * d, generator=gen), heads)
    kv = (scale * torch.randn(b, m, 2 * heads * d, generator=gen)).view(b, m, 2, heads, d)
    return q, kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)


# The network's shapes, smaller: ViT encoder self-attention (odd token counts: h*w + 1 class
# token), decoder cross-attention with as many keys as queries or not, the camera head's 18
# tokens in a batch of 2, one query, and sizes that leave a short last block.
CASES = {
    "encoder 6x64, 347 tokens": ("enc", 1, 347, 347, 6, 64),
    "encoder 3x64 (demo), 49 tokens": ("enc", 1, 49, 49, 3, 64),
    "decoder 8x32, 346 -> 346": ("dec", 1, 346, 346, 8, 32),
    "decoder 8x12 (demo), 48 -> 50": ("dec", 1, 48, 50, 8, 12),
    "camera tokens, batch 2": ("dec", 2, 18, 18, 8, 32),
    "one query": ("dec", 1, 1, 37, 2, 16),
    "batch 3, few keys": ("enc", 3, 101, 101, 2, 16),
}


def _inputs(case, gen, scale=1.0):
    kind, b, n, m, heads, d = CASES[case]
    if kind == "enc":
        return _encoder_qkv(b, n, heads, d, gen, scale)
    return _decoder_qkv(b, n, m, heads, d, gen, scale)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("rows", [None, 16, 7])
def test_blocked_attention_matches_fp64_within_bf16_rounding(case, rows):
    gen = torch.Generator().manual_seed(zlib.crc32(case.encode()))
    # Scaled so that the logits reach about ±10, as in a trained network (unit-variance inputs
    # give a nearly flat softmax that would hide a wrong max or sum).
    q, k, v = _inputs(case, gen, scale=math.sqrt(3.0))
    ref = _reference(q, k, v)
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()
    out = A.blocked_attention(qb, kb, vb, rows=rows)
    assert out.dtype == torch.bfloat16 and out.shape == ref.shape
    err = (out.double() - ref).abs()
    # bf16 keeps 8 bits of mantissa (0.4 % a step) and q, k, v, the scores and the
    # probabilities are each rounded to it: measured 1.1-1.8 % of the largest output at worst and
    # 0.5-1.2 % on average (torch's own bf16 kernel, whose scores stay fp32: 0.5-1.1 % and
    # 0.4-0.5 %). A wrong scale, max, sum or block gives tens of percent.
    assert err.max() < 0.03 * ref.abs().max(), (err.max(), ref.abs().max())
    assert err.mean() < 0.02 * ref.abs().mean(), (err.mean(), ref.abs().mean())


def test_blocked_attention_is_exact_softmax_over_all_keys():
    # One block against several (with a padded last block): the same numbers, bit for bit, since
    # every block holds whole rows of scores.
    gen = torch.Generator().manual_seed(3)
    q, k, v = (t.bfloat16() for t in _encoder_qkv(1, 203, 4, 32, gen, scale=2.0))
    whole = A.blocked_attention(q, k, v, rows=203)
    for rows in (1, 16, 50, 64, 202):
        assert torch.equal(A.blocked_attention(q, k, v, rows=rows), whole), rows


def test_blocked_attention_survives_large_logits():
    # Logits beyond 100: a softmax without its max subtracted would overflow exp().
    gen = torch.Generator().manual_seed(4)
    q, k, v = (t.bfloat16() for t in _encoder_qkv(1, 65, 2, 16, gen, scale=6.0))
    out = A.blocked_attention(q, k, v, rows=16).double().view(65, 2, 16).transpose(0, 1)
    assert torch.isfinite(out).all()
    logits = q.double() @ k.double().transpose(-1, -2) / 4.0          # (1, 2, 65, 65)
    assert logits.abs().max() > 100     # exp(89) is beyond fp32 and bf16
    top = logits[0].topk(2, dim=-1)
    # Where the best key leads by more than 8 (a weight ratio above e^8), the output is that
    # key's value row, to bf16 rounding; elsewhere it lies between the values' extremes.
    clear = top.values[..., 0] - top.values[..., 1] > 8.0
    assert clear.sum() > 20
    picked = torch.gather(v[0].double(), 1, top.indices[..., :1].expand(-1, -1, 16))
    assert torch.allclose(out[clear], picked[clear], rtol=0.02, atol=0.02)
    lo, hi = v[0].double().amin(1, keepdim=True), v[0].double().amax(1, keepdim=True)
    assert ((out >= lo - 0.05) & (out <= hi + 0.05)).all()


def test_split_rows_fits_the_budget_and_pads_less_than_a_row_per_block():
    for heads, n, m in ((6, 2915, 2915), (8, 2914, 2914), (1, 1, 1), (16, 18, 18), (1, 5000, 40)):
        blocks, rows = A.split_rows(heads, n, m)
        assert blocks * rows >= n and blocks * rows - n < blocks
        assert heads * rows * m <= A.BLOCK_ELEMENTS or rows <= 16
    blocks, rows = A.split_rows(6, 2915, 2915)
    assert blocks > 1   # the encoder's full-size attention does not fit one block


def test_attend_is_torch_sdpa_bit_for_bit_outside_the_onednn_bf16_kernels():
    gen = torch.Generator().manual_seed(5)
    q, k, v = _encoder_qkv(1, 97, 3, 64, gen)
    sdpa = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(1, 97, 192)
    assert torch.equal(A.attend(q, k, v), sdpa)
    with onednn_bf16():   # fp32 inputs (exact mode, the camera head) never take the blocked path
        assert torch.equal(A.attend(q, k, v), sdpa)
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()
    sdpa_bf16 = F.scaled_dot_product_attention(qb, kb, vb).transpose(1, 2).reshape(1, 97, 192)
    assert torch.equal(A.attend(qb, kb, vb), sdpa_bf16)
    kernel = FA.attend if FA.suits(qb, kb, vb) else A.blocked_attention
    with onednn_bf16():
        assert torch.equal(A.attend(qb, kb, vb), kernel(qb, kb, vb))
        with onednn_bf16(False):
            assert torch.equal(A.attend(qb, kb, vb), sdpa_bf16)
        assert torch.equal(A.attend(qb, kb, vb), kernel(qb, kb, vb))
    assert torch.equal(A.attend(qb, kb, vb), sdpa_bf16)


def test_fast_plan_picks_the_kernel_by_cpu_feature(monkeypatch):
    assert P.plan(CPU, "exact", cpu_bf16=lambda: "AVX512-BF16").kernels == "torch"
    assert P.plan(CPU, "fast", cpu_bf16=lambda: "AVX512-BF16").kernels == "onednn-bf16"
    # AMX keeps torch's flash kernel, which multiplies on the AMX tiles there.
    assert P.plan(CPU, "fast", cpu_bf16=lambda: "AMX-BF16").kernels == "torch"
    assert P.plan(torch.device("cuda"), "fast").kernels == "torch"
    calls = []
    for module, name in ((A, "blocked_attention"), (FA, "attend")):
        real = getattr(module, name)
        monkeypatch.setattr(module, name, lambda *a, real=real, **kw: calls.append(1) or real(*a, **kw))
    gen = torch.Generator().manual_seed(6)
    x = torch.randn(1, 10, 64, generator=gen)
    for feature, expected in (("AVX512-BF16", 1), ("AMX-BF16", 0)):
        calls.clear()
        with P.plan(CPU, "fast", cpu_bf16=lambda feature=feature: feature).autocast():
            q = split_heads(torch.nn.functional.linear(x, torch.eye(64)), 2)   # bf16 under autocast
            assert q.dtype == torch.bfloat16
            A.attend(q, q, q)
        assert len(calls) == expected, feature
    calls.clear()
    A.attend(q, q, q)       # outside the plan's context: torch's kernel again
    assert not calls


# -- the fused kernel compiled for AVX512-BF16 CPUs (model/fused_attention.py) ---------------------

def _fused_or_skip(d: int = 64, dv: int = 64) -> None:
    if not FA.available(d, dv):
        pytest.skip(f"the fused kernel does not run here: {FA.unavailable_reason()}")


@pytest.mark.parametrize("case", sorted(CASES))
def test_fused_attention_matches_fp64_within_bf16_rounding(case):
    kind, b, n, m, heads, d = CASES[case]
    _fused_or_skip(d, d)
    gen = torch.Generator().manual_seed(zlib.crc32(case.encode()))
    q, k, v = _inputs(case, gen, scale=math.sqrt(3.0))
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()
    ref = _reference(qb, kb, vb)         # exact arithmetic on the same bf16 inputs
    out = FA.attend(qb, kb, vb)
    assert out.dtype == torch.bfloat16 and out.shape == ref.shape
    err = (out.double() - ref).abs()
    # Its scores stay fp32 and the output is rounded once, so what is left is about that last
    # rounding (2^-9 of a value at most): measured at most 0.38 % of the largest output and
    # 0.16-0.21 % on average, as torch's flash kernel gives; the blocked kernel, which rounds
    # scores and probabilities to bf16 too, gives 0.6-1.6 % and 0.4-1.2 %.
    assert err.max() < 0.005 * ref.abs().max(), (err.max(), ref.abs().max())
    assert err.mean() < 0.003 * ref.abs().mean(), (err.mean(), ref.abs().mean())


@pytest.mark.parametrize("n, m, d, dv", [
    (5, 1, 16, 16),      # one key
    (9, 32, 8, 8),       # keys a whole number of steps: the masked tail is empty
    (8, 48, 64, 64),     # ... of 16 but not of 32
    (3, 17, 7, 20),      # odd channel counts, padded to a pair and to 32
    (17, 130, 32, 80),   # five vectors of values: two rows at a time
    (2, 33, 16, 256),    # the widest values it takes
])
def test_fused_attention_pads_any_shape_exactly(n, m, d, dv):
    _fused_or_skip(d, dv)
    gen = torch.Generator().manual_seed(n * 1000 + m)
    q, k = (2 * torch.randn(2, 3, rows, d, generator=gen) for rows in (n, m))
    v = torch.randn(2, 3, m, dv, generator=gen)
    qb, kb, vb = q.bfloat16(), k.bfloat16(), v.bfloat16()
    out = FA.attend(qb, kb, vb)
    ref = _reference(qb.float(), kb.float(), vb.float())
    assert out.shape == (2, n, 3 * dv)
    assert (out.double() - ref).abs().max() < 0.01 * ref.abs().max() + 1e-3
    assert not FA.available(16, 272)      # beyond 16 accumulators a row: the blocked kernel


def test_fused_attention_survives_large_logits_and_splits_over_threads_bit_for_bit(monkeypatch):
    _fused_or_skip(16, 16)
    monkeypatch.setattr(FA, "_PARALLEL_MACS", 0)     # this small call split over threads too
    gen = torch.Generator().manual_seed(4)
    q, k, v = (t.bfloat16() for t in _encoder_qkv(1, 65, 2, 16, gen, scale=6.0))
    logits = q.double() @ k.double().transpose(-1, -2) / 4.0
    assert logits.abs().max() > 100     # exp() of these without the row maximum overflows
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = FA.attend(q, k, v)
        torch.set_num_threads(2)
        two = FA.attend(q, k, v)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)
    out = one.double().view(65, 2, 16).transpose(0, 1)
    assert torch.isfinite(out).all()
    top = logits[0].topk(2, dim=-1)
    clear = top.values[..., 0] - top.values[..., 1] > 8.0
    assert clear.sum() > 20
    picked = torch.gather(v[0].double(), 1, top.indices[..., :1].expand(-1, -1, 16))
    assert torch.allclose(out[clear], picked[clear], rtol=0.01, atol=0.01)


def test_attend_takes_the_fused_kernel_and_falls_back_to_the_blocked_one(monkeypatch):
    _fused_or_skip(64, 64)
    gen = torch.Generator().manual_seed(8)
    q, k, v = (t.bfloat16() for t in _encoder_qkv(1, 97, 3, 64, gen))
    # Only calls large enough to repay the compile take it: ViT-S's encoder on a 658x868
    # network input (2,915 tokens) does, this small one does not.
    big = torch.empty(1, 6, 2915, 64, dtype=torch.bfloat16)
    assert FA.suits(big, big, big) and not FA.suits(q, k, v)
    with onednn_bf16():
        assert torch.equal(A.attend(q, k, v), A.blocked_attention(q, k, v))
        monkeypatch.setattr(FA, "MIN_MACS", 0)
        assert torch.equal(A.attend(q, k, v), FA.attend(q, k, v))
        FA.set_enabled(False)
        try:
            assert torch.equal(A.attend(q, k, v), A.blocked_attention(q, k, v))
        finally:
            FA.set_enabled(True)
        # Without llvmlite (a Python the user names may lack it): the blocked kernel, and why.
        monkeypatch.setattr(FA, "_llvm", {})
        monkeypatch.setattr(FA, "_kernels", {})
        monkeypatch.setitem(sys.modules, "llvmlite", None)
        monkeypatch.setitem(sys.modules, "llvmlite.binding", None)
        assert not FA.available(64, 64)
        assert FA.unavailable_reason() == "llvmlite is not installed"
        assert torch.equal(A.attend(q, k, v), A.blocked_attention(q, k, v))
