"""Angular (camera) module: 4 cls tokens -> domain (FoV, centre) + SH coefficients -> ray field."""
from __future__ import annotations

import math

import torch
from torch import nn

from .layers import MLP, AttentionBlock, Linear
from .sh import sh_basis_deg3

# Tokens per camera level: pinhole/domain, then SH degrees 1, 2, 3.
GROUPS = (3, 3, 5, 7)


class AngularModule(nn.Module):
    def __init__(self, dim: int, heads: int = 8, expansion: int = 4) -> None:
        super().__init__()
        self.latents_pos = nn.Parameter(torch.zeros(1, sum(GROUPS), dim))
        self.aggregate1 = AttentionBlock(dim, heads, expansion, layer_scale=True)
        self.aggregate2 = AttentionBlock(dim, heads, expansion, layer_scale=True)
        self.project_pin = Linear(dim, GROUPS[0] * dim, bias=False)
        self.project_deg1 = Linear(dim, GROUPS[1] * dim, bias=False)
        self.project_deg2 = Linear(dim, GROUPS[2] * dim, bias=False)
        self.project_deg3 = Linear(dim, GROUPS[3] * dim, bias=False)
        self.out_pinhole = MLP(dim, 1, 1)
        self.out_deg1 = MLP(dim, 1, 3)
        self.out_deg2 = MLP(dim, 1, 3)
        self.out_deg3 = MLP(dim, 1, 3)

    def forward(self, tokens: torch.Tensor, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, 4, D) -> K (B, 4) = [hFoV, vFoV, cx, cy], S (B, 15, 3)."""
        b, _, d = tokens.shape
        projections = (self.project_pin, self.project_deg1, self.project_deg2, self.project_deg3)
        # Each level's token expands to k tokens; the group index is the outer part of the channels.
        x = torch.cat([proj(tokens[:, i:i + 1]).reshape(b, k, d)
                       for i, (proj, k) in enumerate(zip(projections, GROUPS))], dim=1)
        pos = self.latents_pos.expand(b, -1, -1)
        x = self.aggregate1(x, pos=pos)
        x = self.aggregate2(x, pos=pos)
        pin, deg1, deg2, deg3 = torch.split(x, GROUPS, dim=1)
        raw = self.out_pinhole(pin).squeeze(-1)
        sh = torch.cat([self.out_deg1(deg1), self.out_deg2(deg2), self.out_deg3(deg3)], dim=1)
        return domain(raw, height, width), sh


def domain(raw: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(B, 3) raw (a, bx, by) -> [hFoV, vFoV, cx, cy] at the network resolution."""
    a, bx, by = raw.unbind(-1)
    hfov = torch.sigmoid(a - 1.1)   # 1.1 makes a = 0 a 90 degree FoV
    vfov = hfov * (height / width)
    scale = torch.tensor([2 * math.pi, 2 * math.pi, width, height], device=raw.device, dtype=raw.dtype)
    return torch.stack([hfov, vfov, torch.sigmoid(bx), torch.sigmoid(by)], dim=1) * scale


def ray_field(K: torch.Tensor, sh: torch.Tensor, height: int, width: int,
              rows_per_chunk: int = 32) -> torch.Tensor:
    """Predicted unit rays (B, 3, H, W): the SH field evaluated on the FoV grid.

    Evaluated in bands of rows so the ~40 elementwise temporaries stay in cache; the values are
    those of the whole-grid formula (every step is per pixel)."""
    K, sh = K.float(), sh.float()
    b = K.shape[0]
    u = torch.arange(width, device=K.device, dtype=torch.float32) + 0.5
    v = torch.arange(height, device=K.device, dtype=torch.float32) + 0.5
    # Longitude depends on the column only and latitude on the row only.
    lon = (u.view(1, 1, -1) - K[:, 2].view(-1, 1, 1)) / width * K[:, 0].view(-1, 1, 1)
    lat = (v.view(1, -1, 1) - K[:, 3].view(-1, 1, 1)) / height * K[:, 1].view(-1, 1, 1)
    sin_lon, cos_lon = torch.sin(lon), torch.cos(lon)
    cos_lat, neg_sin_lat = torch.cos(lat), -torch.sin(lat)
    out = torch.empty(b, height, width, 3, device=K.device, dtype=torch.float32)
    for r0 in range(0, height, rows_per_chunk):
        r1 = min(height, r0 + rows_per_chunk)
        c = cos_lat[:, r0:r1]
        d = torch.stack(torch.broadcast_tensors(c * sin_lon, neg_sin_lat[:, r0:r1], c * cos_lon), dim=-1)
        d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp(min=1e-5)
        rays = torch.bmm(sh_basis_deg3(d).reshape(b, -1, 15), sh)
        rays = rays / torch.linalg.vector_norm(rays, dim=-1, keepdim=True).clamp(min=1e-5)
        out[:, r0:r1] = rays.view(b, r1 - r0, width, 3)
    return out.permute(0, 3, 1, 2)
