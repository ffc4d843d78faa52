"""DINOv2 ViT encoder as UniK3D uses it.

Differences from Meta's DINOv2 that matter numerically: LayerNorm eps 1e-5, the positional
embedding is bicubically resized to an explicit (h, w) size (no offset, no antialias), and the
shared final norm is applied to every tapped block output (and its cls token).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .attention import attend
from .config import Arch
from .errors import UniK3DError
from .layers import LayerScale, Linear
from .precision import bf16_autocast, fp32_region


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = Linear(dim, 3 * dim)
        self.proj = Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        return self.proj(attend(qkv[0], qkv[1], qkv[2]))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = Linear(dim, hidden)
        self.fc2 = Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.fc1.forward_gelu(x))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: int = 4) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-5)
        self.attn = Attention(dim, heads)
        self.ls1 = LayerScale(dim, 1.0)
        self.norm2 = nn.LayerNorm(dim, eps=1e-5)
        self.mlp = Mlp(dim, dim * mlp_ratio)
        self.ls2 = LayerScale(dim, 1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x + gamma * branch in one pass (LayerScale fused into the residual add).
        x = torch.addcmul(x, self.attn(self.norm1(x)), self.ls1.gamma)
        return torch.addcmul(x, self.mlp(self.norm2(x)), self.ls2.gamma)


class Encoder(nn.Module):
    """Returns, for the 4 tapped blocks, patch features (B, h, w, C) and cls tokens (B, 1, C)."""

    def __init__(self, arch: Arch) -> None:
        super().__init__()
        c, p = arch.embed_dim, arch.patch_size
        self.patch_size = p
        self.taps = tuple(i - 1 for i in arch.output_idx)   # 0-based block indices
        self.use_norm = arch.use_norm
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c))
        self.pos_embed = nn.Parameter(torch.zeros(1, arch.pos_grid ** 2 + 1, c))
        # Unused at inference (no registers, no masking) but part of the checkpoints.
        self.register_tokens = nn.Parameter(torch.zeros(1, 1, c))
        self.mask_token = nn.Parameter(torch.zeros(1, c))
        self.patch_embed = PatchEmbed(p, c)
        self.blocks = nn.ModuleList([Block(c, arch.num_heads, 4) for _ in range(arch.depth)])
        self.norm = nn.LayerNorm(c, eps=1e-5)

    def interpolate_pos(self, h: int, w: int, square: bool) -> torch.Tensor:
        pos = self.pos_embed
        n = pos.shape[1] - 1
        if h * w == n and square:
            return pos
        m = int(round(n ** 0.5))
        grid = pos[:, 1:].float().reshape(1, m, m, -1).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False, antialias=False)
        grid = grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([pos[:, :1].float(), grid], dim=1).to(pos.dtype)

    def forward(self, x: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        b, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise UniK3DError(f"network input {H}x{W} is not a multiple of the patch size {p}")
        h, w = H // p, W // p
        if bf16_autocast(x):
            # Under a bf16 autocast the patch embedding stays fp32 (1.3 GFLOP of ViT-S's ~500):
            # in bf16 the image and these weights lose all but 8 bits of mantissa before anything
            # else, and on the demo model's held-out images that alone moved the predicted FoV
            # by up to 2.5 degrees (bench/bench_precision.py).
            with fp32_region(x):
                tokens = self.patch_embed(x.float())
        else:
            tokens = self.patch_embed(x)
        # (Under CUDA autocast the fp16 patch tokens are promoted to fp32 by this cat, as in the
        # official code; the positional embedding is then added in the tokens' dtype.)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos(h, w, H == W).to(tokens.dtype)
        feats, cls = [], []
        last = max(self.taps)
        for i, block in enumerate(self.blocks[: last + 1]):
            tokens = block(tokens)
            if i in self.taps:
                out = self.norm(tokens) if self.use_norm else tokens
                cls.append(out[:, :1])
                feats.append(out[:, 1:].reshape(b, h, w, -1))
        return feats, cls
