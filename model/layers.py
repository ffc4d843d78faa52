"""Building blocks shared by the decoder modules.

Attribute names are those of the official state dict, so `load_state_dict(strict=True)` works.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from . import packed
from .attention import attend
from .kernels import onednn_bf16_on
from .precision import autocast_off, bf16_autocast


class Linear(nn.Linear):
    """nn.Linear (same parameters and state-dict names) that, in fast mode on an AVX512-BF16 CPU
    (kernels.onednn_bf16), multiplies with prepacked bf16 weights (model/packed.py)."""

    def _packed_path(self, x: torch.Tensor) -> bool:
        return onednn_bf16_on() and x.device.type == "cpu" and bf16_autocast(x) and packed.available()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self._packed_path(x):
            return packed.linear(self, x)
        return super().forward(x)

    def forward_gelu(self, x: torch.Tensor) -> torch.Tensor:
        """gelu(self(x)), exact (erf) GELU; fused into the matrix multiply on the packed path."""
        if self._packed_path(x):
            return packed.linear(self, x, gelu=True)
        return F.gelu(super().forward(x))


class LayerScale(nn.Module):
    """Per-channel residual gain (`*.gamma` in the checkpoints)."""

    def __init__(self, dim: int, init: float = 1e-4) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class MLP(nn.Module):
    """LayerNorm -> Linear -> exact GELU -> Linear (decoder MLPs and the angular heads)."""

    def __init__(self, dim: int, expansion: int = 4, output_dim: int | None = None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.proj1 = Linear(dim, dim * expansion)
        self.proj2 = Linear(dim * expansion, output_dim or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj2(self.proj1.forward_gelu(self.norm(x)))


def split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    """(B, N, heads*d) -> (B, heads, N, d), a view."""
    b, n, c = x.shape
    return x.view(b, n, heads, c // heads).transpose(1, 2)


class AttentionBlock(nn.Module):
    """Decoder attention block: separate LayerNorms for the query and context paths, bias-free
    q / kv / out projections, kv channels laid out [all k heads | all v heads],
    an optional positional term added to q only, then an MLP branch. With `layer_scale=False`
    (the radial prompt blocks) the residual branches are not scaled."""

    def __init__(self, dim: int, heads: int = 8, expansion: int = 4, layer_scale: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.mlp = MLP(dim, expansion)
        self.kv = Linear(dim, 2 * dim, bias=False)
        self.q = Linear(dim, dim, bias=False)
        self.norm_attnx = nn.LayerNorm(dim)
        self.norm_attnctx = nn.LayerNorm(dim)
        self.out = Linear(dim, dim, bias=False)
        if layer_scale:
            self.ls1_1 = LayerScale(dim)
            self.ls2 = LayerScale(dim)
        else:
            self.ls1_1 = nn.Identity()
            self.ls2 = nn.Identity()

    def attn(self, x: torch.Tensor, context: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        b, n, d = x.shape
        q = split_heads(self.q(self.norm_attnx(x)), self.heads)
        kv = self.kv(self.norm_attnctx(context))
        m = kv.shape[1]
        kv = kv.view(b, m, 2, self.heads, d // self.heads)
        k = kv[:, :, 0].transpose(1, 2)
        v = kv[:, :, 1].transpose(1, 2)
        if pos is not None:
            q = q + split_heads(pos, self.heads)
        return self.out(attend(q, k, v))

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                pos: torch.Tensor | None = None) -> torch.Tensor:
        context = x if context is None else context
        x = x + self.ls1_1(self.attn(x, context, pos))
        return x + self.ls2(self.mlp(x))


class AttentionLayer(nn.Module):
    """A stack of AttentionBlocks (`prompt_camera.{i}.layers.{j}`); one block in the checkpoints."""

    def __init__(self, num_blocks: int, dim: int, heads: int, expansion: int, layer_scale: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            [AttentionBlock(dim, heads, expansion, layer_scale) for _ in range(num_blocks)])

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, context)
        return x


class ResidualConvUnit(nn.Module):
    """z + gamma * conv2(lrelu(conv1(lrelu(z)))), 3x3 zero-padded convs."""

    def __init__(self, dim: int, kernel_size: int = 3) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((1, dim, 1, 1), 1e-4))
        pad = (kernel_size - 1) // 2
        self.conv1 = nn.Conv2d(dim, dim, kernel_size, padding=pad)
        self.conv2 = nn.Conv2d(dim, dim, kernel_size, padding=pad)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv1(F.leaky_relu(x, 0.01))                 # x is kept for the residual
        y = self.conv2(F.leaky_relu(y, 0.01, inplace=True))
        if bf16_autocast(x):
            # Autocast would widen this to fp32 (gamma is fp32) only for the next convolution to
            # round it back to bf16, a copy each way of the decoder's largest activations.
            # torch's bf16 addcmul computes in fp32 and rounds once.
            with autocast_off(x):
                return torch.addcmul(x.to(y.dtype), self.gamma.to(y.dtype), y)
        return torch.addcmul(x, self.gamma, y)


class ResUpsampleBil(nn.Module):
    """Residual conv units, a 1x1 conv to `out_dim`, then x2 bilinear (align_corners=False)."""

    def __init__(self, dim: int, out_dim: int, num_layers: int = 2, kernel_size: int = 3) -> None:
        super().__init__()
        self.convs = nn.ModuleList([ResidualConvUnit(dim, kernel_size) for _ in range(num_layers)])
        self.up = nn.Sequential(nn.Conv2d(dim, out_dim, 1),
                                nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = conv(x)
        return self.up(x)
