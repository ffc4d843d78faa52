"""Pre- and post-processing around the network, exactly as the official `infer`.

The arithmetic (padding to the aspect-ratio bounds, the resize factor, the 14-multiple rounding)
is plain Python on ints/floats, so it can be tested against hand-computed numbers.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .errors import UniK3DError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LEVELS = 10


def pixel_bounds(level: int, bounds: tuple[float, float] = (200_000, 600_000)) -> tuple[float, float]:
    """Pixel-count band of a resolution level: 0..9 pick one of 10 equal bins of `bounds`;
    -1 is the official default when no level is set (the whole band)."""
    if isinstance(level, bool) or not isinstance(level, numbers.Integral) or not -1 <= level < LEVELS:
        raise UniK3DError(f"resolution_level {level!r} is not an integer from -1 to {LEVELS - 1}")
    level = int(level)
    lo, hi = bounds
    if level == -1:
        return lo, hi
    # Same float expression as the official code, so bin edges round identically.
    interval = (hi - lo) / LEVELS
    return level * interval + lo, (level + 1) * interval + lo


def get_paddings(height: int, width: int, ratio_bounds: tuple[float, float] = (0.5, 2.5)
                 ) -> tuple[tuple[int, int, int, int], tuple[int, int]]:
    """(left, right, top, bottom) zero padding that brings W/H into `ratio_bounds`, and the
    padded (H, W). Too wide: pad top/bottom; too tall: pad left/right (extra pixel at the end)."""
    ratio = width / height
    target = min(ratio_bounds[1], max(ratio_bounds[0], ratio))
    if ratio > target:
        new_h = round(width / target)
        top = (new_h - height) // 2
        return (0, 0, top, new_h - height - top), (new_h, width)
    if ratio < target:
        new_w = round(height * target)
        left = (new_w - width) // 2
        return (left, new_w - width - left, 0, 0), (height, new_w)
    return (0, 0, 0, 0), (height, width)


def get_resize_factor(height: int, width: int, bounds: tuple[float, float], multiple: int = 14
                      ) -> tuple[float, tuple[int, int]]:
    """Scale factor f that brings H*W into `bounds`, and the network size: each side rounded,
    then rounded *up* to a multiple of 14 (so H*W may exceed the upper bound)."""
    n = height * width
    target = min(bounds[1], max(bounds[0], n))
    f = (target / n) ** 0.5
    new_h = math.ceil(round(height * f) / multiple) * multiple
    new_w = math.ceil(round(width * f) / multiple) * multiple
    return f, (new_h, new_w)


@dataclass(frozen=True)
class Plan:
    """Everything the pre/post-processing of one image size needs."""
    input_hw: tuple[int, int]
    paddings: tuple[int, int, int, int]    # left, right, top, bottom
    padded_hw: tuple[int, int]
    resize_factor: float                    # unrounded: the camera is scaled by this
    net_hw: tuple[int, int]
    pixel_bounds: tuple[float, float]


def make_plan(height: int, width: int, level: int = 9,
              bounds: tuple[float, float] = (200_000, 600_000),
              ratio_bounds: tuple[float, float] = (0.5, 2.5), multiple: int = 14) -> Plan:
    if height < 1 or width < 1:
        raise UniK3DError(f"image size {width}x{height} is empty")
    px = pixel_bounds(level, bounds)
    pads, (hp, wp) = get_paddings(height, width, ratio_bounds)
    f, net_hw = get_resize_factor(hp, wp, px, multiple)
    return Plan((height, width), pads, (hp, wp), f, net_hw, px)


def normalize(rgb: torch.Tensor) -> torch.Tensor:
    """uint8-valued (B, 3, H, W) -> ImageNet-standardised float32 (x/255 - mean) / std."""
    x = rgb.float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def _pad_resize(x: torch.Tensor, plan: Plan) -> torch.Tensor:
    left, right, top, bottom = plan.paddings
    if any(plan.paddings):
        x = F.pad(x, (left, right, top, bottom), value=0.0)
    return F.interpolate(x, size=plan.net_hw, mode="bilinear", align_corners=False)


def prepare_image(rgb: torch.Tensor, plan: Plan) -> torch.Tensor:
    """uint8-valued (B, 3, H0, W0) -> network input (B, 3, H, W). The *normalised* image is
    zero-padded, so the padding is the mean colour."""
    return _pad_resize(normalize(rgb), plan)


def prepare_rays(rays: torch.Tensor, plan: Plan) -> torch.Tensor:
    """Known rays (B, 3, H0, W0) -> (B, 3, H, W): zero-padded, resized, not renormalised."""
    return _pad_resize(rays.float(), plan)


def postprocess(out: dict[str, torch.Tensor], plan: Plan) -> dict[str, torch.Tensor]:
    """Network-resolution points / rays / confidence -> input size.

    Each is bilinearly resized to the padded size and cropped; distance and depth come from the
    resized points, the resized rays are renormalised."""
    hp, wp = plan.padded_hw
    left, right, top, bottom = plan.paddings
    # One interpolate call for all 7 channels: bilinear works channel by channel, so this gives
    # the same numbers as three calls, with one pass over memory.
    stack = torch.cat([out["points"].float(), out["rays"].float(), out["confidence"].float()], dim=1)
    stack = F.interpolate(stack.contiguous(), size=(hp, wp), mode="bilinear", align_corners=False)
    stack = stack[..., top:hp - bottom, left:wp - right]
    points, rays, confidence = stack[:, :3], stack[:, 3:6], stack[:, 6:7]
    return {
        "points": points,
        "rays": rays / _channel_norm(rays).clamp(min=1e-5),
        "distance": _channel_norm(points),
        "depth": points[:, 2:3],
        "confidence": confidence,
    }


def _channel_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the 3 channels of (B, 3, H, W), (B, 1, H, W), written out on the
    channel planes: a reduction over dim 1 of a cropped view is a slow strided loop in torch."""
    x, y, z = v[:, 0:1], v[:, 1:2], v[:, 2:3]
    return torch.sqrt(torch.addcmul(torch.addcmul(x * x, y, y), z, z))
