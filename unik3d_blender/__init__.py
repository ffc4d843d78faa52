"""UniK3D for Blender: one photo or a video strip → metric mesh, point cloud and camera rig.

Importable as a plain library in the bpy module (`import unik3d_blender`), and registered as an
extension through the repository root's `__init__.py`. Never imports torch: inference runs in a
separate worker process (see docs/ARCHITECTURE.md).
"""
from __future__ import annotations

import importlib

# Public names and the module each lives in; resolved lazily so that importing the package stays
# cheap and a headless script only pays for what it uses.
_PUBLIC = {
    "reconstruct_image": "pipeline.reconstruct",
    "build_from_prediction": "pipeline.build",
    "ReconstructOptions": "pipeline.options",
    "Prediction": "prediction",
    "fit_camera": "camera.rays",
    "CameraFit": "lens.camera_fit",
    "camera_rays": "camera.rays",
    "ReconstructJob": "pipeline.job",
    # A built UniK3D camera: exact OSL rig ⇄ parametric fit, and the official camera JSON.
    "set_exact_rig": "camera.rig",
    "write_camera_json": "camera.rig",
    "reconstruct_strip": "video",
    "reconstruct_video": "video",
    "ShotOptions": "video",
}

__all__ = sorted(_PUBLIC) + ["register", "unregister"]


def __getattr__(name: str):
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def register() -> None:
    from . import ui
    ui.register()


def unregister() -> None:
    from . import ui
    ui.unregister()
