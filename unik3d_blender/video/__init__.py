"""Video strips → animated reconstruction: frame-exact, streamed to a PC2 cache.

Public API (works in the bpy module and `blender -b --python`):
    reconstruct_strip(strip=None, scene=None, frame_start=None, frame_end=None, step=1, ...)
    reconstruct_video(path, frames, ...)             # headless: frame N = N-th video frame
    ShotOptions(...)                                 # the options of both, checked when made
    shot.combine(cache_dir) / shot.build_from_cache(meta)  # chunks of one shot → one shot
The UI (operator `unik3d.reconstruct_strip`, panels) lives in `ui/strip_ops.py`.

The names resolve lazily, so the shot maths (`fuse`, `fuse_mesh`, `stabilise`, `solve_scale`,
`grid`, `pc2`, `attrs`) imports where bpy cannot: the evaluation command uses it.
"""
from __future__ import annotations

import importlib

_PUBLIC = ("reconstruct_strip", "reconstruct_video", "default_cache_dir", "make_strip_job", "ShotOptions")
__all__ = list(_PUBLIC)


def __getattr__(name: str):
    if name == "ShotOptions":   # no bpy: the command line checks its options before Blender loads
        value = importlib.import_module(".options", __name__).ShotOptions
    elif name in _PUBLIC:
        value = getattr(importlib.import_module(".reconstruct", __name__), name)
    else:
        try:  # a submodule read as an attribute (`video.strip`)
            value = importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value
