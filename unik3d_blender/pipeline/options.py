"""What a reconstruction is asked to do: one dataclass, checked when it is made.

`reconstruct_image`, `ReconstructJob`, the operator and the command line all describe a run with
a `ReconstructOptions`; its fields are the keyword options of `reconstruct_image`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from .. import validate
from ..worker.protocol import LoadSettings


@dataclass(frozen=True)
class ReconstructOptions:
    weights: str | None = None              # file, folder or hub id; None = the bundled model
    resolution_level: int = 9               # the network's resolution band, 0–9
    outputs: tuple[str, ...] = validate.OUTPUTS
    python: str | None = None               # interpreter with torch for the worker
    device: str = "cpu"
    precision: str = "exact"                # exact (fp32) | fast (bf16/fp16 where the hardware has it)
    allow_network: bool = False             # hub downloads
    mesh_step: int | None = None            # a mesh vertex every N pixels (None: automatic)
    points_step: int | None = None          # a point every N pixels (None: automatic)
    max_stretch: float | None = None        # depth-jump threshold of the mesh cleanup
    exact_rig: str = "AUTO"                 # auto | always | never
    ray_map_dir: str | None = None          # where the exact rig's ray map is written
    keep_prediction: str | None = None      # also copy the raw prediction .npz here
    worker_root: str | None = None          # the folder holding model/ (default: this extension)
    runtime_dir: str | None = None          # the managed runtime's folder, used when no `python`
    align: str = "level"                    # auto | floor | level: stand the rig on its floor
    scale: float | None = None              # rescale the rig about the camera by this factor
    passes: str | None = None               # also write the compositing passes EXR here (handoff/)
    passes_half: bool = False               # … as half floats instead of float32
    up_axis: str = "Z"                      # Z | Y: the world up of the passes written

    def __post_init__(self) -> None:
        checked = {
            "weights": validate.check_weights(self.weights),
            "resolution_level": validate.check_resolution_level(self.resolution_level),
            "outputs": validate.check_outputs(self.outputs),
            "device": str(self.device or "cpu"),
            "precision": validate.check_precision(self.precision),
            "allow_network": bool(self.allow_network),
            "mesh_step": validate.check_step(self.mesh_step, "mesh step"),
            "points_step": validate.check_step(self.points_step, "point step"),
            "max_stretch": validate.check_max_stretch(self.max_stretch),
            "exact_rig": validate.check_exact_rig(self.exact_rig),
            "align": validate.check_align(self.align),
            "scale": validate.check_scale(self.scale),
            "passes": (validate.check_output_file(self.passes, "passes file", (".exr",))
                       if self.passes not in (None, "") else None),
            "passes_half": bool(self.passes_half),
            "up_axis": validate.check_up_axis(self.up_axis),
        }
        for key in ("python", "ray_map_dir", "keep_prediction", "worker_root", "runtime_dir"):
            value = getattr(self, key)
            checked[key] = os.fspath(value) if value is not None else None
        for key, value in checked.items():
            object.__setattr__(self, key, value)

    def check_image_size(self, height: int, width: int) -> None:
        """The density steps asked for, against the size of the image they sample."""
        if "mesh" in self.outputs:
            validate.check_step_fits(self.mesh_step, height, width, "mesh step")
        if "points" in self.outputs:
            validate.check_step_fits(self.points_step, height, width, "point step")

    @property
    def load_settings(self) -> LoadSettings:
        """What the worker must have loaded for this run."""
        return LoadSettings(self.weights, self.device, self.allow_network, self.precision)

    @classmethod
    def make(cls, options: ReconstructOptions | None = None, **fields: Any) -> ReconstructOptions:
        """`options` with `fields` replaced (or the defaults with `fields`); an unknown keyword is
        a one-line error naming it."""
        return validate.make_options(cls, options, fields, "reconstruction")
