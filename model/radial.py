"""Radial module: camera-prompted features -> upsampled latents -> log distance / log confidence."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .layers import AttentionLayer, Linear, ResUpsampleBil
from .precision import autocast_off


def embed_rays(rays: torch.Tensor, h: int, w: int, dim: int) -> torch.Tensor:
    """(B, 3, H, W) rays -> (B, h*w, dim) sine Fourier features of (polar, azimuth)."""
    b, _, H, W = rays.shape
    if (H, W) != (h, w):
        rays = F.interpolate(rays, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    r = rays.permute(0, 2, 3, 1).reshape(b, h * w, 3)
    r = r / torch.linalg.vector_norm(r, dim=-1, keepdim=True).clamp(min=1e-4)
    x, y, z = r.unbind(-1)
    polar = torch.acos(z)
    sign = torch.where(x >= 0, 1.0, -1.0).to(x.dtype)   # x == 0 counts as positive
    azimuth = torch.atan2(y, x.abs().clamp(min=1e-3) * sign)
    angles = torch.stack([polar, azimuth], dim=-1).unsqueeze(-1)           # (B, N, 2, 1)
    bands = dim // 2
    scales = 2.0 ** torch.linspace(0.0, math.log2(max(h, w) // 2), bands,
                                   device=rays.device, dtype=angles.dtype)
    return torch.sin(angles * scales * math.pi).flatten(-2)                # [polar | azimuth]


class RadialModule(nn.Module):
    def __init__(self, dim: int, heads: int = 8, expansion: int = 4,
                 depths: tuple[int, ...] = (2, 2, 2), num_prompt_blocks: int = 1) -> None:
        super().__init__()
        self.dim = dim
        self.ups = nn.ModuleList()
        self.depth_mlp = nn.ModuleList()
        self.process_features = nn.ModuleList()
        self.prompt_camera = nn.ModuleList(
            [AttentionLayer(num_prompt_blocks, dim, heads, expansion, layer_scale=False)
             for _ in range(4)])
        self.to_latents = Linear(dim, dim)
        for i, depth in enumerate(depths):
            cur = min(dim, 2 * dim // 2 ** i)
            nxt = 2 * dim // 2 ** (i + 1)
            self.process_features.append(
                nn.ConvTranspose2d(dim, cur, kernel_size=max(1, 2 * i), stride=max(1, 2 * i)))
            self.ups.append(ResUpsampleBil(cur, nxt, num_layers=depth))
            last = i == len(depths) - 1
            self.depth_mlp.append(nn.Sequential(nn.LayerNorm(nxt), Linear(nxt, nxt))
                                  if last else nn.Identity())
        out = nxt
        self.confidence_mlp = nn.Sequential(nn.LayerNorm(out), Linear(out, out))
        self.to_depth_lr = nn.Conv2d(out, out // 2, 3, padding=1, padding_mode="reflect")
        self.to_confidence_lr = nn.Conv2d(out, out // 2, 3, padding=1, padding_mode="reflect")
        self.to_depth_hr = _hr_head(out // 2)
        self.to_confidence_hr = _hr_head(out // 2)

    def forward(self, features: list[torch.Tensor], rays: torch.Tensor,
                taps: dict | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """features: 4 x (B, h, w, D); rays (B, 3, H, W) -> log distance, log confidence
        (B, 1, H, W, before clipping) and the low-resolution latents (B, D, h, w)."""
        b, h, w, d = features[0].shape
        H, W = rays.shape[-2:]
        emb = embed_rays(rays, h, w, d)
        cond = [prompt(f.reshape(b, h * w, d), emb) for prompt, f in zip(self.prompt_camera, features)]
        if taps is not None:
            taps["rays_embedding"] = emb
            for i, c in enumerate(cond):
                taps[f"conditioned_features_{i}"] = c
        # Token-major (B, h*w, D) tensors viewed as channels-last (B, D, h, w): no copies, and
        # the convolutions below run in channels-last, which oneDNN handles without reorders.
        latents = _as_image(self.to_latents(cond[0]), h, w)
        z = latents
        for i, up in enumerate(self.ups):
            z = up(z + _patch_deconv(self.process_features[i], cond[i + 1], h, w))
            if taps is not None and i == 0:
                taps["ups_out_0"] = z
        hi = z.permute(0, 2, 3, 1)     # channels-last storage: this view is contiguous
        # One head after the other, so only one head's full-resolution tensors are alive.
        # (The official depth head also resizes its features to their own size with
        # align_corners=True: a no-op, skipped.)
        logd = _head(hi, self.depth_mlp[-1], self.to_depth_lr, self.to_depth_hr, H, W)
        logc = _head(hi, self.confidence_mlp, self.to_confidence_lr, self.to_confidence_hr, H, W)
        return logd, logc, latents


def _hr_head(c: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c, 32, 3, padding=1, padding_mode="reflect"),
                         nn.LeakyReLU(0.01), nn.Conv2d(32, 1, 1))


def _up(x: torch.Tensor, H: int, W: int) -> torch.Tensor:
    return F.interpolate(x, size=(H, W), mode="bilinear", align_corners=True)


def _reflect_pad(x: torch.Tensor, pad: tuple[int, int, int, int]) -> torch.Tensor:
    """F.pad(x, pad, mode="reflect") in x's own dtype. Autocast runs reflection padding in fp32
    (it is on its fp32 list), which under fast mode turned each bf16 activation into an fp32 copy
    that the convolution after it rounded back to bf16."""
    with autocast_off(x):
        return F.pad(x, pad, mode="reflect")


def _reflect_conv(conv: nn.Conv2d, x: torch.Tensor) -> torch.Tensor:
    """`conv` (padding_mode="reflect") as nn.Conv2d computes it, with the padding in x's dtype."""
    ph, pw = conv.padding
    return F.conv2d(_reflect_pad(x, (pw, pw, ph, ph)), conv.weight, conv.bias, conv.stride, 0,
                    conv.dilation, conv.groups)


def _head(hi: torch.Tensor, mlp: nn.Module, lr: nn.Conv2d, hr: nn.Sequential, H: int, W: int) -> torch.Tensor:
    """LN + Linear per pixel, 3x3 reflect conv, align_corners=True resize to (H, W), then the
    full-resolution 3x3 reflect conv -> LeakyReLU -> 1x1 conv, in bands of rows."""
    x = _up(_reflect_conv(lr, mlp(hi).permute(0, 3, 1, 2)), H, W)
    return _banded_hr(x, hr)


def _banded_hr(x: torch.Tensor, hr: nn.Sequential, rows: int = 64) -> torch.Tensor:
    """`hr` (reflect-padded 3x3 conv, LeakyReLU, 1x1 conv) evaluated band by band: each band
    takes one neighbouring row from either side (reflection only at the image border), so every
    output pixel sees the same 3x3 neighbourhood as the whole-image conv, and the padded input and
    the 32-channel activation never exist at full size."""
    conv3, conv1 = hr[0], hr[2]
    b, _, height, width = x.shape
    out = torch.empty(b, 1, height, width, device=x.device, dtype=x.dtype)
    for r0 in range(0, height, rows):
        r1 = min(height, r0 + rows)
        lo, hi = max(0, r0 - 1), min(height, r1 + 1)
        band = _reflect_pad(x[:, :, lo:hi], (1, 1, int(r0 == 0), int(r1 == height)))
        y = F.leaky_relu(F.conv2d(band, conv3.weight, conv3.bias), 0.01, inplace=True)
        out[:, :, r0:r1] = F.conv2d(y, conv1.weight, conv1.bias)
    return out


def _as_image(tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, h*w, C) -> (B, C, h, w) view with channels-last strides."""
    b, _, c = tokens.shape
    return tokens.view(b, h, w, c).permute(0, 3, 1, 2)


def _patch_deconv(deconv: nn.ConvTranspose2d, tokens: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """ConvTranspose2d with kernel == stride (no overlap, no padding) on (B, h*w, C) tokens, as
    one matmul: every token writes its own k x k patch. Returns a channels-last (B, O, kh, kw)."""
    weight, bias = deconv.weight, deconv.bias         # (C, O, k, k), (O,)
    c, o, k, _ = weight.shape
    b = tokens.shape[0]
    mat = weight.permute(0, 2, 3, 1).reshape(c, k * k * o)          # columns ordered (p, q, o)
    y = torch.addmm(bias.repeat(k * k), tokens.reshape(b * h * w, c), mat)
    if k == 1:
        return _as_image(y.view(b, h * w, o), h, w)
    y = y.view(b, h, w, k, k, o).permute(0, 1, 3, 2, 4, 5).reshape(b, h * k * w * k, o)
    return _as_image(y, h * k, w * k)
