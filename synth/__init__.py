"""Synthetic ground truth for any camera: procedural scenes rendered with Cycles, with per-pixel
rays, distance and depth read back from the render (docs/DATASET.md has the folder format).

    python -m synth --out DIR --count N --seed S [--size 160x120]
                                   [--groups pinhole,fisheye,pano]
    python -m synth clips --out DIR --count N --seed S [--frames 8]     (synth.clips)

`Session` and `generate` need bpy and load it when first used; the analytic set
(`synth.moving_set`) is numpy only.
"""
from __future__ import annotations

import importlib

__all__ = ["Session", "generate"]


def __getattr__(name: str):
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(".generate", __name__), name)
    globals()[name] = value
    return value
