"""Linear layers with prepacked bf16 weights (model/packed.py): fast mode on an AVX512-BF16 CPU
only, the same numbers as autocast's bf16 linear layers, and a packed weight that follows the
module's weight."""
from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
F = torch.nn.functional

from model import packed  # noqa: E402
from model.kernels import onednn_bf16  # noqa: E402
from model.layers import Linear  # noqa: E402

pytestmark = pytest.mark.skipif(not packed.available(), reason="torch built without oneDNN")


def _layer(i, o, bias=True, seed=0):
    gen = torch.Generator().manual_seed(seed)
    layer = Linear(i, o, bias=bias)
    with torch.no_grad():
        layer.weight.copy_(torch.randn(o, i, generator=gen) / i ** 0.5)
        if bias:
            layer.bias.copy_(0.1 * torch.randn(o, generator=gen))
    return layer.eval(), torch.randn(1, 37, i, generator=gen)


@pytest.mark.parametrize("bias", [True, False])
def test_packed_linear_equals_autocast_linear(bias):
    layer, x = _layer(96, 160, bias)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
        plain = F.linear(x, layer.weight, layer.bias)          # autocast: bf16 in, bf16 out
        with onednn_bf16():
            out = layer(x)                                    # fp32 input, cast like autocast
            out_bf16 = layer(x.bfloat16())
    assert out.dtype == torch.bfloat16 and out.shape == (1, 37, 160)
    # The same bf16 operands and fp32 accumulation: equal to within one bf16 step of the result.
    step = plain.float().abs().clamp(min=2 ** -8) * 2 ** -7
    assert ((out.float() - plain.float()).abs() <= step).all()
    assert torch.equal(out, out_bf16)


def test_fused_gelu_is_gelu_of_the_linear_layer():
    layer, x = _layer(64, 256, seed=1)
    ref = F.gelu(F.linear(x.bfloat16().double(), layer.weight.bfloat16().double(),
                          layer.bias.bfloat16().double()))
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16), onednn_bf16():
        fused = layer.forward_gelu(x)
        separate = F.gelu(F.linear(x, layer.weight, layer.bias))   # autocast's path
    err, err_separate = (fused.double() - ref).abs(), (separate.double() - ref).abs()
    # Applied to the fp32 sum before rounding, not after: no less accurate than autocast's.
    assert err.max() <= err_separate.max() + 1e-6 and err.mean() <= err_separate.mean()
    assert err.max() < 0.02


def test_packed_path_only_inside_fast_mode_and_exact_is_nn_linear():
    layer, x = _layer(48, 80, seed=2)
    nn_layer = torch.nn.Linear(48, 80)
    nn_layer.load_state_dict(layer.state_dict())
    with torch.inference_mode():
        assert torch.equal(layer(x), nn_layer(x))                    # exact: nn.Linear itself
        assert torch.equal(layer.forward_gelu(x), F.gelu(nn_layer(x)))
        with onednn_bf16():                                          # no autocast: fp32 still
            assert torch.equal(layer(x), nn_layer(x))
        calls = []
        real = packed.linear
        try:
            packed.linear = lambda *a, **kw: calls.append(1) or real(*a, **kw)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                layer(x)                                             # autocast, torch's kernels
                assert not calls
                with onednn_bf16():
                    layer(x)
                    layer.forward_gelu(x)
            assert len(calls) == 2
        finally:
            packed.linear = real


def test_packed_weight_follows_the_module_weight():
    layer, x = _layer(32, 32, seed=3)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16), onednn_bf16():
        before = layer(x)
        again = layer(x)
    assert torch.equal(before, again)
    for change in (lambda: layer.weight.mul_(-2.0), lambda: layer.bias.add_(1.0)):
        with torch.no_grad():
            change()
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16), onednn_bf16():
            after = layer(x)
            plain = F.linear(x, layer.weight, layer.bias)
        step = plain.float().abs().clamp(min=2 ** -8) * 2 ** -7
        assert ((after.float() - plain.float()).abs() <= step).all()
        assert not torch.equal(after, before)
        before = after
