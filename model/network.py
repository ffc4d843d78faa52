"""The UniK3D network: DINOv2 encoder + angular and radial decoder modules.

`UniK3D(arch).state_dict()` has exactly the names and shapes of the official checkpoints
(`keys_vit{s,b,l}.json`), so they load with `strict=True`.
"""
from __future__ import annotations

import torch
from torch import nn

from .angular import AngularModule, ray_field
from .config import Arch
from .encoder import Encoder
from .layers import Linear
from .precision import fp32_region
from .radial import RadialModule


class ListAdapter(nn.Module):
    """One Linear per encoder level (`input_adapters.{i}`)."""

    def __init__(self, in_dim: int, out_dim: int, levels: int = 4) -> None:
        super().__init__()
        self.input_adapters = nn.ModuleList([Linear(in_dim, out_dim) for _ in range(levels)])

    def forward(self, xs: list[torch.Tensor]) -> list[torch.Tensor]:
        return [adapter(x) for adapter, x in zip(self.input_adapters, xs)]


class Decoder(nn.Module):
    def __init__(self, arch: Arch) -> None:
        super().__init__()
        d = arch.hidden_dim
        # Frozen and unused in the forward pass; kept so that checkpoints load strictly.
        self.level_embeds = nn.Parameter(torch.zeros(1, 1, 4, d), requires_grad=False)
        self.input_adapter = ListAdapter(arch.embed_dim, d)
        self.camera_token_adapter = ListAdapter(arch.embed_dim, d)
        self.angular_module = AngularModule(d, arch.decoder_heads, arch.expansion)
        self.radial_module = RadialModule(d, arch.decoder_heads, arch.expansion)


class UniK3D(nn.Module):
    def __init__(self, arch: Arch) -> None:
        super().__init__()
        self.arch = arch
        self.pixel_encoder = Encoder(arch)
        self.pixel_decoder = Decoder(arch)

    def forward_net(self, x: torch.Tensor, rays: torch.Tensor | None = None,
                    intermediates: bool = False) -> dict[str, torch.Tensor]:
        """Network-resolution outputs for a normalised, padded, resized image x (B, 3, H, W).

        `rays` (B, 3, H, W): known camera rays; they replace the predicted rays for both the
        conditioning and the output. Returns rays, distance, confidence, points,
        depth (B, c, H, W), intrinsics (B, 4), sh_coeffs (B, 15, 3), lowres_features
        (B, D, h, w), and with `intermediates` the taps named as in the reference npz.
        """
        B, _, H, W = x.shape
        dec = self.pixel_decoder
        feats, cls = self.pixel_encoder(x)
        taps: dict[str, torch.Tensor] | None = {} if intermediates else None
        if taps is not None:
            for i, (f, c) in enumerate(zip(feats, cls)):
                taps[f"enc_features_{i}"] = f
                taps[f"enc_cls_{i}"] = c
        features = dec.input_adapter(feats)
        tokens = torch.cat(dec.camera_token_adapter(cls), dim=1)
        # Under a fast-mode autocast the camera head and the SH ray field stay fp32 (the official
        # code keeps the ray field fp32 on CUDA): a few tokens only, and every ray depends on them.
        with fp32_region(x):
            K, sh = dec.angular_module(tokens.float(), H, W)
            if rays is None:
                rays = ray_field(K, sh, H, W)
        logd, logc, lowres = dec.radial_module(features, rays, taps)
        logd, logc = logd.float(), logc.float()     # the geometry below is fp32
        distance = torch.exp(logd.clamp(-8.0, 8.0) + 2.0)
        confidence = torch.exp(logc.clamp(-8.0, 10.0))
        points = rays * distance
        out = {"rays": rays, "distance": distance, "confidence": confidence, "points": points,
               "depth": points[:, 2:3], "intrinsics": K, "sh_coeffs": sh, "lowres_features": lowres}
        if taps is not None:
            taps["radial_logdepth"] = logd
            taps["radial_logconf"] = logc
            out.update(taps)
        return out

    forward = forward_net


def expected_shapes(arch: Arch) -> dict[str, tuple[int, ...]]:
    """{name: shape} of the state dict for `arch`, built on the meta device (no memory, no init)."""
    with torch.device("meta"):
        net = UniK3D(arch)
    return {k: tuple(v.shape) for k, v in net.state_dict().items()}
