"""bf16 attention in one pass over the keys, compiled for this CPU at first use with llvmlite.

Fast mode on a CPU whose bf16 arithmetic is AVX512-BF16 (without AMX) had its attention at about
half its time in oneDNN's bf16 matrix multiplies and half in what lies between them: the scores
written out to memory, torch's softmax over them (about 1.1 ns a score a thread), the
probabilities read back. This kernel, written below in LLVM IR and compiled by llvmlite for the
host CPU, keeps a tile of R = 8 queries' scores in the core's own caches:

- scores: s = q·k for all keys, 32 keys at a time with vdpbf16ps (bf16 pairs, fp32 sums) into
  16 accumulators, stored as fp32 in an R × keys scratch (no bf16 rounding of the scores);
- softmax numerators per query: its maximum m, then e = exp(c·(s − m)) with c = log₂e/√d, as
  2^round(t) · 2^(t − round(t)), the latter a degree-5 polynomial on [−½, ½] (relative error
  about 2e-6, far below bf16's 2^-9), written in bf16 with its fp32 sum kept;
- output: Σ e·v with vdpbf16ps again (key pairs), divided by the sum in fp32 and rounded once to
  bf16.

Queries, keys and values are first copied, head by head, into the layout the instruction reads
(pack_q/k/v in the same module: channel pairs of each key, the pair of keys of each value
channel, zero-padded to whole tiles). Heads and tiles are independent, so both steps are split
over torch's thread count with Python threads (a ctypes call releases the GIL).

Used only where llvmlite imports, LLVM reports AVX-512F and AVX512-BF16 for this CPU and the
kernel compiles (about 0.1 s per head size, once a process), and only for calls of at least
MIN_MACS multiply-adds (`suits`); elsewhere model/attention.py keeps its blocked kernel over
oneDNN.
"""
from __future__ import annotations

import ctypes
import math
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import torch

ROWS = 8                      # queries per tile
KEYS = 32                     # keys per score step (two vectors of 16)
MAX_DV = 256                  # value channels one row's 16 accumulators hold
_PARALLEL_MACS = 1 << 24      # below this many multiply-adds a call runs on one thread
# Below this many multiply-adds a call keeps the blocked kernel: the fused one saves about 3 ms
# per 10^9 of them on the CPU it was measured on, and compiling it costs about 0.1 s per head
# size once a process, so small networks and images never wait for the compiler.
MIN_MACS = 1 << 30
LABEL = "unik3d::fused_attention"   # how a call shows in torch.profiler

_F = "<16 x float>"
_B = "<32 x bfloat>"
_LOG2E = math.log2(math.e)
# Taylor coefficients of 2^f = e^(f ln 2), highest first: ln2^k / k!, k = 5..1.
_POLY = [math.log(2) ** k / math.factorial(k) for k in (5, 4, 3, 2, 1)]


def _lit(x: float) -> str:
    """An LLVM float literal: x rounded to fp32, written as the double it equals."""
    f32 = struct.unpack("<f", struct.pack("<f", x))[0]
    return "0x%016X" % struct.unpack("<Q", struct.pack("<d", f32))[0]


def _splat(x: float) -> str:
    return f"{_F} splat (float {_lit(x)})"


_HEADER = f"""
declare {_F} @llvm.x86.avx512bf16.dpbf16ps.512({_F}, {_B}, {_B})
declare {_F} @llvm.maxnum.v16f32({_F}, {_F})
declare float @llvm.vector.reduce.fmax.v16f32({_F})
declare float @llvm.vector.reduce.fadd.v16f32(float, {_F})
declare {_F} @llvm.roundeven.v16f32({_F})
declare {_F} @llvm.fma.v16f32({_F}, {_F}, {_F})
declare {_F} @llvm.x86.avx512.mask.scalef.ps.512({_F}, {_F}, {_F}, i16, i32)
declare {_F} @llvm.masked.load.v16f32.p0(ptr, i32, <16 x i1>, {_F})

; one bf16 pair (32 bits) at %p, in every lane
define internal {_B} @pair(ptr %p) alwaysinline {{
  %x = load i32, ptr %p, align 4
  %v0 = insertelement <16 x i32> poison, i32 %x, i64 0
  %v = shufflevector <16 x i32> %v0, <16 x i32> poison, <16 x i32> zeroinitializer
  %b = bitcast <16 x i32> %v to {_B}
  ret {_B} %b
}}

define internal {_F} @splat(float %x) alwaysinline {{
  %v0 = insertelement {_F} poison, float %x, i64 0
  %v = shufflevector {_F} %v0, {_F} poison, <16 x i32> zeroinitializer
  ret {_F} %v
}}
"""


def _exp2_ir() -> str:
    lines, acc = [], _splat(_POLY[0])
    for i, c in enumerate(_POLY[1:] + [1.0]):
        lines.append(f"  %p{i} = call {_F} @llvm.fma.v16f32({_F} %f, {acc}, {_splat(c)})")
        acc = f"{_F} %p{i}"
    body = "\n".join(lines)
    return f"""
define internal {_F} @exp2v({_F} %t) alwaysinline {{
  %n = call {_F} @llvm.roundeven.v16f32({_F} %t)
  %f = fsub {_F} %t, %n
{body}
  %e = call {_F} @llvm.x86.avx512.mask.scalef.ps.512({acc}, {_F} %n, {_F} undef, i16 -1, i32 4)
  ret {_F} %e
}}
"""


def _counted_loop(counter: str, bound: str, phis: str, body: list[str], after: list[str]) -> str:
    """The rest of a function from its entry block on: %counter from 0 while below `bound`, with
    `phis` (accumulators entering as zero from %entry, updated in %body), then `after`."""
    nl = "\n"
    return f"""  br label %loop
loop:
  %{counter} = phi i64 [0, %entry], [%{counter}1, %body]
{phis}
  %more = icmp ult i64 %{counter}, {bound}
  br i1 %more, label %body, label %done
body:
{nl.join(body)}
  %{counter}1 = add i64 %{counter}, 1
  br label %loop
done:
{nl.join(after)}
  ret void
}}
"""


def _scores_ir(d: int) -> str:
    """s_tile(q, kp, mpad, j, sbuf): scores of the tile's ROWS queries with keys j..j+31."""
    acc = [(r, c) for r in range(ROWS) for c in range(2)]
    phis = "\n".join(f"  %a{r}_{c} = phi {_F} [zeroinitializer, %entry], [%n{r}_{c}, %body]"
                     for r, c in acc)
    body = ["  %ko = mul i64 %p, %mpad",
            "  %kj = add i64 %ko, %j",
            "  %ke = shl i64 %kj, 1",
            "  %k0p = getelementptr bfloat, ptr %kp, i64 %ke",
            "  %k1p = getelementptr bfloat, ptr %k0p, i64 32",
            f"  %k0 = load {_B}, ptr %k0p, align 4",
            f"  %k1 = load {_B}, ptr %k1p, align 4",
            "  %qc = shl i64 %p, 1"]
    for r in range(ROWS):
        body += [f"  %qo{r} = add i64 %qc, {r * d}",
                 f"  %qp{r} = getelementptr bfloat, ptr %q, i64 %qo{r}",
                 f"  %qb{r} = call {_B} @pair(ptr %qp{r})"]
        for c in range(2):
            body.append(f"  %n{r}_{c} = call {_F} @llvm.x86.avx512bf16.dpbf16ps.512("
                        f"{_F} %a{r}_{c}, {_B} %qb{r}, {_B} %k{c})")
    store = []
    for r in range(ROWS):
        store += [f"  %so{r} = mul i64 %mpad, {r}",
                  f"  %sj{r} = add i64 %so{r}, %j",
                  f"  %s{r}_0 = getelementptr float, ptr %sbuf, i64 %sj{r}",
                  f"  %s{r}_1 = getelementptr float, ptr %s{r}_0, i64 16",
                  f"  store {_F} %a{r}_0, ptr %s{r}_0, align 4",
                  f"  store {_F} %a{r}_1, ptr %s{r}_1, align 4"]
    return ("\ndefine internal void @s_tile(ptr %q, ptr %kp, i64 %mpad, i64 %j, ptr %sbuf) alwaysinline {\n"
            "entry:\n" + _counted_loop("p", str(d // 2), phis, body, store))


def _softmax_ir() -> str:
    """softmax_row(srow, prow, m, mpad, c, sum): the numerators of one query's m scores (of
    mpad) in bf16, zeros after them; their fp32 sum to *sum."""
    ninf = f"splat (float {_lit(-math.inf)})"
    lanes = ", ".join(f"i64 {i}" for i in range(16))
    return f"""
define internal void @softmax_row(ptr %srow, ptr %prow, i64 %m, i64 %mpad, float %c, ptr %sum) alwaysinline {{
entry:
  %mv = and i64 %m, -16
  %rem = sub i64 %m, %mv
  %rem0 = insertelement <16 x i64> poison, i64 %rem, i64 0
  %remv = shufflevector <16 x i64> %rem0, <16 x i64> poison, <16 x i32> zeroinitializer
  %mask = icmp ult <16 x i64> <{lanes}>, %remv
  br label %mloop
mloop:
  %i = phi i64 [0, %entry], [%i1, %mbody]
  %a0 = phi {_F} [{ninf}, %entry], [%b0, %mbody]
  %a1 = phi {_F} [{ninf}, %entry], [%b1, %mbody]
  %i1 = add i64 %i, 32
  %cm = icmp sle i64 %i1, %mv
  br i1 %cm, label %mbody, label %m16
mbody:
  %x0p = getelementptr float, ptr %srow, i64 %i
  %x1p = getelementptr float, ptr %x0p, i64 16
  %x0 = load {_F}, ptr %x0p, align 4
  %x1 = load {_F}, ptr %x1p, align 4
  %b0 = call nnan {_F} @llvm.maxnum.v16f32({_F} %a0, {_F} %x0)
  %b1 = call nnan {_F} @llvm.maxnum.v16f32({_F} %a1, {_F} %x1)
  br label %mloop
m16:
  %a01 = call nnan {_F} @llvm.maxnum.v16f32({_F} %a0, {_F} %a1)
  %has16 = icmp slt i64 %i, %mv
  br i1 %has16, label %m16body, label %mtail
m16body:
  %x2p = getelementptr float, ptr %srow, i64 %i
  %x2 = load {_F}, ptr %x2p, align 4
  %a2 = call nnan {_F} @llvm.maxnum.v16f32({_F} %a01, {_F} %x2)
  br label %mtail
mtail:
  %a3 = phi {_F} [%a01, %m16], [%a2, %m16body]
  %xtp = getelementptr float, ptr %srow, i64 %mv
  %xt = call {_F} @llvm.masked.load.v16f32.p0(ptr %xtp, i32 4, <16 x i1> %mask, {_F} {ninf})
  %a4 = call nnan {_F} @llvm.maxnum.v16f32({_F} %a3, {_F} %xt)
  %mx = call nnan float @llvm.vector.reduce.fmax.v16f32({_F} %a4)
  %cv = call {_F} @splat(float %c)
  %nbs0 = fmul float %mx, %c
  %nbs = fneg float %nbs0
  %nb = call {_F} @splat(float %nbs)
  br label %eloop
eloop:
  %j = phi i64 [0, %mtail], [%j1, %ebody]
  %s = phi {_F} [zeroinitializer, %mtail], [%s1, %ebody]
  %ce = icmp slt i64 %j, %mv
  br i1 %ce, label %ebody, label %etail
ebody:
  %xp = getelementptr float, ptr %srow, i64 %j
  %x = load {_F}, ptr %xp, align 4
  %t = call {_F} @llvm.fma.v16f32({_F} %x, {_F} %cv, {_F} %nb)
  %e = call {_F} @exp2v({_F} %t)
  %s1 = fadd {_F} %s, %e
  %eb = fptrunc {_F} %e to <16 x bfloat>
  %pp = getelementptr bfloat, ptr %prow, i64 %j
  store <16 x bfloat> %eb, ptr %pp, align 2
  %j1 = add i64 %j, 16
  br label %eloop
etail:
  %xt2 = call {_F} @llvm.masked.load.v16f32.p0(ptr %xtp, i32 4, <16 x i1> %mask, {_F} zeroinitializer)
  %tt = call {_F} @llvm.fma.v16f32({_F} %xt2, {_F} %cv, {_F} %nb)
  %et0 = call {_F} @exp2v({_F} %tt)
  %et = select <16 x i1> %mask, {_F} %et0, {_F} zeroinitializer
  %st = fadd {_F} %s, %et
  %ebt = fptrunc {_F} %et to <16 x bfloat>
  %ppt = getelementptr bfloat, ptr %prow, i64 %mv
  store <16 x bfloat> %ebt, ptr %ppt, align 2
  %tot = call reassoc float @llvm.vector.reduce.fadd.v16f32(float 0.0, {_F} %st)
  store float %tot, ptr %sum, align 4
  %z0 = add i64 %mv, 16
  br label %zloop
zloop:
  %z = phi i64 [%z0, %etail], [%z1, %zbody]
  %cz = icmp slt i64 %z, %mpad
  br i1 %cz, label %zbody, label %done
zbody:
  %zp = getelementptr bfloat, ptr %prow, i64 %z
  store <16 x bfloat> zeroinitializer, ptr %zp, align 2
  %z1 = add i64 %z, 16
  br label %zloop
done:
  ret void
}}
"""


def _values_ir(dv: int) -> tuple[str, int]:
    """pv_group(pbuf, vp, mpad, o, ostride, sums, r0): outputs of G tile rows from r0 (G·dv/16
    accumulators, at most 16), Σ e·v over the key pairs, divided by their sums, rounded to bf16 at o (row stride
    ostride)."""
    nv = dv // 16
    group = ROWS                  # rows at a time: at most 16 accumulators, a divisor of ROWS
    while group * nv > 16:
        group //= 2
    acc = [(g, c) for g in range(group) for c in range(nv)]
    phis = "\n".join(f"  %a{g}_{c} = phi {_F} [zeroinitializer, %entry], [%n{g}_{c}, %body]"
                     for g, c in acc)
    body = [f"  %vo = mul i64 %kp, {dv * 2}",
            "  %kp2 = shl i64 %kp, 1"]
    for c in range(nv):
        body += [f"  %vo{c} = add i64 %vo, {32 * c}",
                 f"  %vp{c} = getelementptr bfloat, ptr %vp, i64 %vo{c}",
                 f"  %v{c} = load {_B}, ptr %vp{c}, align 4"]
    for g in range(group):
        body += [f"  %po{g} = add i64 %prow{g}, %kp2",
                 f"  %pp{g} = getelementptr bfloat, ptr %pbuf, i64 %po{g}",
                 f"  %pb{g} = call {_B} @pair(ptr %pp{g})"]
        for c in range(nv):
            body.append(f"  %n{g}_{c} = call {_F} @llvm.x86.avx512bf16.dpbf16ps.512("
                        f"{_F} %a{g}_{c}, {_B} %pb{g}, {_B} %v{c})")
    starts = []
    for g in range(group):
        starts += [f"  %row{g} = add i64 %r0, {g}",
                   f"  %prow{g} = mul i64 %row{g}, %mpad"]
    out = []
    for g in range(group):
        out += [f"  %sp{g} = getelementptr float, ptr %sums, i64 %row{g}",
                f"  %sum{g} = load float, ptr %sp{g}, align 4",
                f"  %inv{g} = fdiv float 1.0, %sum{g}",
                f"  %iv{g} = call {_F} @splat(float %inv{g})",
                f"  %oo{g} = mul i64 %ostride, %row{g}"]
        for c in range(nv):
            out += [f"  %y{g}_{c} = fmul {_F} %a{g}_{c}, %iv{g}",
                    f"  %yb{g}_{c} = fptrunc {_F} %y{g}_{c} to <16 x bfloat>",
                    f"  %oc{g}_{c} = add i64 %oo{g}, {16 * c}",
                    f"  %op{g}_{c} = getelementptr bfloat, ptr %o, i64 %oc{g}_{c}",
                    f"  store <16 x bfloat> %yb{g}_{c}, ptr %op{g}_{c}, align 2"]
    head = ("\ndefine internal void @pv_group(ptr %pbuf, ptr %vp, i64 %mpad, ptr %o, i64 %ostride, "
            "ptr %sums, i64 %r0) alwaysinline {\nentry:\n  %pairs = lshr i64 %mpad, 1\n")
    return head + "\n".join(starts) + "\n" + _counted_loop("kp", "%pairs", phis, body, out), group


def _pack_ir(name: str, width: int, target: list[str]) -> str:
    """name(src, stride, cols, rows, padded_rows, dst): copies a rows × cols bf16 matrix (rows
    `stride` elements apart, columns contiguous) into the kernel's layout, zero beyond it up to
    padded_rows × width; `target` computes %di, the destination index of element (%j, %c)."""
    nl = "\n"
    return f"""
define void @{name}(ptr %src, i64 %stride, i64 %cols, i64 %rows, i64 %padded, ptr %dst) {{{{
entry:
  br label %jloop
jloop:
  %j = phi i64 [0, %entry], [%j1, %jnext]
  %cj = icmp ult i64 %j, %padded
  br i1 %cj, label %jstart, label %exit
jstart:
  %jin = icmp ult i64 %j, %rows
  %jo = mul i64 %j, %stride
  br label %cloop
cloop:
  %c = phi i64 [0, %jstart], [%c1, %stored]
  %cc = icmp ult i64 %c, {width}
  br i1 %cc, label %cbody, label %jnext
cbody:
  %cin = icmp ult i64 %c, %cols
  %in = and i1 %jin, %cin
  br i1 %in, label %read, label %store
read:
  %so = add i64 %jo, %c
  %sp = getelementptr i16, ptr %src, i64 %so
  %x = load i16, ptr %sp, align 2
  br label %store
store:
  %val = phi i16 [0, %cbody], [%x, %read]
{nl.join(target)}
  %dp = getelementptr i16, ptr %dst, i64 %di
  store i16 %val, ptr %dp, align 2
  br label %stored
stored:
  %c1 = add i64 %c, 1
  br label %cloop
jnext:
  %j1 = add i64 %j, 1
  br label %jloop
exit:
  ret void
}}}}
""".replace("{{", "{").replace("}}", "}")


def _packs_ir(d: int, dv: int) -> str:
    # queries: rows of d channels; keys: (d/2, keys, 2), channel pairs of each key; values:
    # (keys/2, dv, 2), the pair of keys of each channel (what vdpbf16ps multiplies pairwise).
    queries = _pack_ir("pack_q", d, [f"  %jr = mul i64 %j, {d}", "  %di = add i64 %jr, %c"])
    keys = _pack_ir("pack_k", d, ["  %cp = lshr i64 %c, 1", "  %cpm = mul i64 %cp, %padded",
                                  "  %cj2 = add i64 %cpm, %j", "  %cj3 = shl i64 %cj2, 1",
                                  "  %codd = and i64 %c, 1", "  %di = add i64 %cj3, %codd"])
    values = _pack_ir("pack_v", dv, ["  %jp = lshr i64 %j, 1", f"  %jpm = mul i64 %jp, {dv}",
                                     "  %jc = add i64 %jpm, %c", "  %jc2 = shl i64 %jc, 1",
                                     "  %jodd = and i64 %j, 1", "  %di = add i64 %jc2, %jodd"])
    return queries + keys + values


def _module_ir(d: int, dv: int) -> str:
    values, group = _values_ir(dv)
    return _HEADER + _exp2_ir() + _scores_ir(d) + _softmax_ir() + values + _packs_ir(d, dv) + f"""
; tiles x ROWS queries (rows of d bf16) at %q against m keys (mpad after padding, laid out as
; (d/2, mpad, 2) at %kp) and values ((mpad/2, dv, 2) at %vp): outputs, rows of dv bf16 ostride
; apart, at %o. Scratch: %sbuf ROWS x mpad fp32, %pbuf ROWS x mpad bf16, %sums ROWS fp32.
define void @attend(ptr %q, ptr %kp, ptr %vp, ptr %o, i64 %tiles, i64 %m, i64 %mpad, i64 %ostride,
                    ptr %sbuf, ptr %pbuf, ptr %sums, float %c) {{
entry:
  br label %tile
tile:
  %t = phi i64 [0, %entry], [%t1, %valued]
  %more = icmp ult i64 %t, %tiles
  br i1 %more, label %start, label %exit
start:
  %qoff = mul i64 %t, {ROWS * d}
  %qt = getelementptr bfloat, ptr %q, i64 %qoff
  %orow = mul i64 %t, {ROWS}
  %ooff = mul i64 %orow, %ostride
  %ot = getelementptr bfloat, ptr %o, i64 %ooff
  br label %sloop
sloop:
  %j = phi i64 [0, %start], [%j1, %sbody]
  %cs = icmp ult i64 %j, %mpad
  br i1 %cs, label %sbody, label %rloop
sbody:
  call void @s_tile(ptr %qt, ptr %kp, i64 %mpad, i64 %j, ptr %sbuf)
  %j1 = add i64 %j, {KEYS}
  br label %sloop
rloop:
  %r = phi i64 [0, %sloop], [%r1, %rbody]
  %cr = icmp ult i64 %r, {ROWS}
  br i1 %cr, label %rbody, label %gloop
rbody:
  %ro = mul i64 %mpad, %r
  %srow = getelementptr float, ptr %sbuf, i64 %ro
  %prow = getelementptr bfloat, ptr %pbuf, i64 %ro
  %sum = getelementptr float, ptr %sums, i64 %r
  call void @softmax_row(ptr %srow, ptr %prow, i64 %m, i64 %mpad, float %c, ptr %sum)
  %r1 = add i64 %r, 1
  br label %rloop
gloop:
  %g = phi i64 [0, %rloop], [%g1, %gbody]
  %cg = icmp ult i64 %g, {ROWS}
  br i1 %cg, label %gbody, label %valued
gbody:
  call void @pv_group(ptr %pbuf, ptr %vp, i64 %mpad, ptr %ot, i64 %ostride, ptr %sums, i64 %g)
  %g1 = add i64 %g, {group}
  br label %gloop
valued:
  %t1 = add i64 %t, 1
  br label %tile
exit:
  ret void
}}
"""


_ARGS = [ctypes.c_void_p] * 4 + [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 3 + [ctypes.c_float]
_KERNEL = ctypes.CFUNCTYPE(None, *_ARGS)
_PACK = ctypes.CFUNCTYPE(None, ctypes.c_void_p, *[ctypes.c_int64] * 4, ctypes.c_void_p)
_lock = threading.Lock()
_llvm: dict = {}            # "binding" (llvmlite.binding) once set up, or "why" it cannot be
_kernels: dict = {}         # (d, dv) -> (attend, pack_q, pack_k, pack_v, engine) or None
_compile_seconds = 0.0
_enabled = True
_pool: ThreadPoolExecutor | None = None
_pool_size = 0


def padded_dims(d: int, dv: int) -> tuple[int, int]:
    """The head sizes the kernel runs at: query/key channels to a whole pair, value channels to
    a whole vector of 16 (the padding is zeros and changes no result)."""
    return d + d % 2, -(-dv // 16) * 16


def _machine():
    """A new LLVM target machine for this CPU (an execution engine takes ownership of the one it
    is given), or None with the reason in `_llvm["why"]`."""
    if "why" in _llvm:
        return None
    try:
        import llvmlite.binding as llvm
    except ImportError:
        _llvm["why"] = "llvmlite is not installed"
        return None
    try:
        llvm.initialize_native_target()
        llvm.initialize_native_asmprinter()
        features = llvm.get_host_cpu_features()
        if not (features.get("avx512f") and features.get("avx512bf16")):
            _llvm["why"] = "this CPU has no AVX-512F with AVX512-BF16"
            return None
        target = llvm.Target.from_default_triple()
        machine = target.create_target_machine(cpu=llvm.get_host_cpu_name(),
                                               features=features.flatten(), opt=3)
    except Exception as exc:    # an llvmlite whose API differs: the blocked kernel instead
        _llvm["why"] = f"llvmlite could not target this CPU ({type(exc).__name__}: {exc})"
        return None
    _llvm["binding"] = llvm
    return machine


def _compile(d: int, dv: int):
    global _compile_seconds
    t0 = time.perf_counter()
    machine = _machine()
    if machine is None:
        return None
    llvm = _llvm["binding"]
    try:
        module = llvm.parse_assembly(_module_ir(d, dv))
        module.verify()
        builder = llvm.create_pass_builder(machine, llvm.create_pipeline_tuning_options(speed_level=3))
        builder.getModulePassManager().run(module, builder)
        engine = llvm.create_mcjit_compiler(module, machine)
        engine.finalize_object()
        packs = [_PACK(engine.get_function_address(f"pack_{x}")) for x in "qkv"]
        return (_KERNEL(engine.get_function_address("attend")), *packs, engine)
    except Exception as exc:    # an LLVM that reads this IR differently: the blocked kernel
        _llvm["why"] = f"the kernel did not compile with this llvmlite ({type(exc).__name__}: {exc})"
        return None
    finally:
        _compile_seconds += time.perf_counter() - t0


def available(d: int, dv: int) -> bool:
    """Whether `attend` runs here for heads of d query/key and dv value channels (compiles the
    kernel for that size on the first call)."""
    if not _enabled:
        return False
    key = padded_dims(d, dv)
    if key[1] > MAX_DV:
        return False
    with _lock:
        if key not in _kernels:
            _kernels[key] = _compile(*key)
    return _kernels[key] is not None


def suits(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> bool:
    """Whether this (B, H, N, d) x (B, H, M, d) x (B, H, M, dv) attention takes the fused kernel:
    large enough to repay compiling it, and `available` for its head size."""
    b, h, n, d = q.shape
    macs = b * h * n * k.shape[-2] * (d + v.shape[-1])
    return macs >= MIN_MACS and available(d, v.shape[-1])


def unavailable_reason() -> str:
    """Why `available()` was False ("" when it was not)."""
    return _llvm.get("why", "")


def compile_seconds() -> float:
    """Time spent setting up LLVM and compiling kernels in this process so far."""
    return _compile_seconds


def set_enabled(enabled: bool) -> None:
    """Switch the kernel on or off for this process (benchmarks compare both paths)."""
    global _enabled
    _enabled = enabled


def _workers(n: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    if _pool is None or _pool_size != n:
        if _pool is not None:
            _pool.shutdown(wait=True)
        _pool, _pool_size = ThreadPoolExecutor(n, thread_name_prefix="unik3d-attention"), n
    return _pool


def _split(total: int, work, threads: int) -> None:
    """work(lo, hi) over 0..total-1 in `threads` contiguous parts (at most), one on this thread
    and the others on the pool's."""
    parts = max(1, min(threads, total))
    bounds = [total * i // parts for i in range(parts + 1)]
    if parts == 1:
        work(0, total)
        return
    pool = _workers(parts - 1)
    jobs = [pool.submit(work, a, z) for a, z in zip(bounds[:-2], bounds[1:-1])]
    work(bounds[-2], bounds[-1])
    for job in jobs:
        job.result()


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax(q kᵀ / √d) v for bf16 CPU (B, H, N, d) queries and (B, H, M, d) keys and
    (B, H, M, dv) values, as (B, N, H·dv) with the heads merged. `available(d, dv)` must be True."""
    b, h, n, d = q.shape
    m, dv = k.shape[2], v.shape[3]
    dp, dvp = padded_dims(d, dv)
    fn, pack_q, pack_k, pack_v = _kernels[(dp, dvp)][:4]
    q, k, v = (x if x.stride(-1) == 1 else x.contiguous() for x in (q, k, v))
    bh, tiles = b * h, -(-n // ROWS)
    # Room for the masked last vector of scores and a whole number of 32-key steps.
    mpad = -(-(m // 16 * 16 + 16) // KEYS) * KEYS
    qp = q.new_empty(bh, tiles * ROWS, dp)
    kp = k.new_empty(bh, dp // 2, mpad, 2)
    vp = v.new_empty(bh, mpad // 2, dvp, 2)
    # Outputs straight into the (B, tokens, H, dv) layout the output projection reads.
    out = q.new_empty(b, tiles * ROWS, h, dvp)
    ostride = h * dvp
    scale = (d ** -0.5) * _LOG2E

    def pack(lo: int, hi: int) -> None:
        for i in range(lo, hi):
            bi, hj = divmod(i, h)
            pack_q(q[bi, hj].data_ptr(), q.stride(2), d, n, tiles * ROWS, qp[i].data_ptr())
            pack_k(k[bi, hj].data_ptr(), k.stride(2), d, m, mpad, kp[i].data_ptr())
            pack_v(v[bi, hj].data_ptr(), v.stride(2), dv, m, mpad, vp[i].data_ptr())

    def run(lo: int, hi: int) -> None:
        """Tiles lo..hi-1, numbered head by head (unit = head · tiles + tile)."""
        sbuf = torch.empty(ROWS, mpad)
        pbuf = torch.empty(ROWS, mpad, dtype=torch.bfloat16)
        sums = torch.empty(ROWS)
        unit = lo
        while unit < hi:
            i, t = divmod(unit, tiles)
            count = min(tiles - t, hi - unit)
            bi, hj = divmod(i, h)
            fn(qp[i, t * ROWS:].data_ptr(), kp[i].data_ptr(), vp[i].data_ptr(),
               out[bi, t * ROWS:, hj].data_ptr(), count, m, mpad, ostride,
               sbuf.data_ptr(), pbuf.data_ptr(), sums.data_ptr(), scale)
            unit += count

    # Handing work to another thread costs tens of microseconds: small calls stay on this one.
    threads = torch.get_num_threads() if bh * n * m * (d + dv) >= _PARALLEL_MACS else 1
    _split(bh, pack, threads)
    _split(bh * tiles, run, threads)
    out = out[:, :n]
    if dvp != dv:
        out = out[..., :dv]
    return out.reshape(b, n, h * dv)
