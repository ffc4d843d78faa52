"""Synthetic ground truth for any camera: procedural scenes rendered with Cycles, with per-pixel
rays, distance and depth read back from the render (docs/DATASET.md has the folder format).

    python -m synth --out DIR --count N --seed S [--size 160x120]
                                   [--groups pinhole,fisheye,pano]
"""
from __future__ import annotations

from .generate import Session, generate

__all__ = ["Session", "generate"]
