"""Linear layers for fast mode on an AVX512-BF16 CPU: bf16 weights reordered once into oneDNN's
own blocked layout, the bias (and a following exact GELU) applied inside the matrix multiply.

Under autocast, every call of a linear layer converts its fp32 weight to bf16 and oneDNN then
reorders it for its bf16 dot-product instructions, before a separate pass adds the bias; the
GELU after it is one more pass over the activations. Here the weight is converted and reordered
once per module (kept until the weight changes) and torch's `mkldnn._linear_pointwise` (the op
torch's own compiler uses for frozen CPU models) multiplies, adds the bias and applies the GELU in
one go. The rounding is the same as autocast's (bf16 inputs and weights, fp32 accumulation, a
bf16 result); with GELU fused it is applied to the fp32 sum before the rounding, not after.
"""
from __future__ import annotations

import functools
import weakref

import torch
from torch import nn

# module -> ((versions and storage of its weight and bias), packed bf16 weight, bf16 bias or None)
_PACKED: "weakref.WeakKeyDictionary[nn.Linear, tuple]" = weakref.WeakKeyDictionary()


@functools.cache
def available() -> bool:
    """Whether this torch build has the oneDNN ops (a build without them runs autocast's path)."""
    ops = torch.ops.mkldnn
    try:
        return (torch.backends.mkldnn.is_available() and callable(ops._linear_pointwise)
                and callable(ops._reorder_linear_weight))
    except (AttributeError, RuntimeError):
        return False


def _packed(module: nn.Linear) -> tuple[torch.Tensor, torch.Tensor | None]:
    weight, bias = module.weight, module.bias
    key = (weight._version, weight.data_ptr(),
           None if bias is None else (bias._version, bias.data_ptr()))
    entry = _PACKED.get(module)
    if entry is None or entry[0] != key:
        with torch.inference_mode():
            packed = torch.ops.mkldnn._reorder_linear_weight(weight.detach().to(torch.bfloat16))
            b = None if bias is None else bias.detach().to(torch.bfloat16)
        entry = (key, packed, b)
        _PACKED[module] = entry
    return entry[1], entry[2]


def linear(module: nn.Linear, x: torch.Tensor, gelu: bool = False) -> torch.Tensor:
    """module(x) (then exact GELU when `gelu`) in bf16 with the packed weight; x of any shape
    (..., in_features)."""
    weight, bias = _packed(module)
    shape = x.shape
    x2 = x.reshape(-1, shape[-1]).to(torch.bfloat16).contiguous()
    if gelu:
        y = torch.ops.mkldnn._linear_pointwise(x2, weight, bias, "gelu", [], "none")
    else:
        y = torch.ops.mkldnn._linear_pointwise(x2, weight, bias, "none", [], "")
    return y.view(*shape[:-1], y.shape[-1])
