"""What a shot run is asked to do: one dataclass, checked when it is made (no bpy).

`reconstruct_strip`, `reconstruct_video`, the strip operator and the video command line all
describe a run with a `ShotOptions`; its fields are their keyword options. Which frames, which
strip and which scene are the call's own arguments, not options.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from .. import choices, validate
from ..errors import AddonError
from ..worker.protocol import LoadSettings
from .grid import DEFAULT_MAX_VERTICES

# A shot's outputs: the ray fan is a photo's viewport aid and has no animated form.
SHOT_OUTPUTS = choices.DEFAULT_OUTPUTS


@dataclass(frozen=True)
class ShotOptions:
    weights: str | None = None              # file, folder or hub id; None = the bundled model
    resolution_level: int = 9               # the network's resolution band, 0–9
    outputs: tuple[str, ...] = SHOT_OUTPUTS
    python: str | None = None               # interpreter with torch for the worker
    runtime_dir: str | None = None          # the managed runtime's folder, used when no `python`
    device: str = "cpu"
    precision: str = "exact"                # exact (fp32) | fast (bf16/fp16 where the hardware has it)
    allow_network: bool = False             # hub downloads
    step: int = 1                           # every n-th frame
    lock_lens: bool = False                 # one lens for the whole range
    lens_frames: tuple[int, ...] | None = None   # frames the locked lens is estimated from
    lens_samples: int = 5                   # how many of them
    max_vertices: int = DEFAULT_MAX_VERTICES     # the animated grid's size per frame
    cache_dir: str | None = None            # the frame cache (default: next to the .blend)
    along_camera: str | None = None         # an animated camera the shot follows (video/along.py)
    stabilise: str = "off"                  # off | scale | scale+lens (video/stabilise.py)
    keep_npz: bool = False                  # keep the worker's per-frame files after ingesting
    model_key: str | None = None            # names the network for the cache (default: from weights)
    passes: str | None = None               # a folder: one compositing passes EXR per frame (handoff/)
    passes_half: bool = False               # … as half floats instead of float32
    up_axis: str = "Z"                      # Z | Y: the world up of the passes written

    def __post_init__(self) -> None:
        outputs = validate.check_outputs(self.outputs)
        bad = [o for o in outputs if o not in SHOT_OUTPUTS]
        if bad:
            raise AddonError(f"a shot cannot make the {bad[0]!r} output (choose from {', '.join(SHOT_OUTPUTS)})")
        checked = {
            "weights": validate.check_weights(self.weights),
            "resolution_level": validate.check_resolution_level(self.resolution_level),
            "outputs": outputs,
            "device": str(self.device or "cpu"),
            "precision": validate.check_precision(self.precision),
            "allow_network": bool(self.allow_network),
            "step": validate.check_count(self.step, "frame step", unit="frames") or 1,
            "lock_lens": bool(self.lock_lens),
            "lens_frames": _frames(self.lens_frames, "lens frames"),
            "lens_samples": validate.check_count(self.lens_samples, "lens samples", unit="frames") or 5,
            "max_vertices": _max_vertices(self.max_vertices),
            "stabilise": validate.check_stabilise(self.stabilise),
            "keep_npz": bool(self.keep_npz),
            "passes": (validate.check_output_folder(self.passes, "passes")
                       if self.passes not in (None, "") else None),
            "passes_half": bool(self.passes_half),
            "up_axis": validate.check_up_axis(self.up_axis),
        }
        for key in ("python", "runtime_dir", "cache_dir"):
            value = getattr(self, key)
            checked[key] = os.fspath(value) if value not in (None, "") else None
        for key in ("along_camera", "model_key"):
            value = getattr(self, key)
            checked[key] = str(value) if value not in (None, "") else None
        for key, value in checked.items():
            object.__setattr__(self, key, value)
        if self.model_key is None:
            object.__setattr__(self, "model_key", model_key(self.weights))

    @classmethod
    def make(cls, options: ShotOptions | None = None, **fields: Any) -> ShotOptions:
        """`options` with `fields` replaced (or the defaults with `fields`); an unknown keyword is
        a one-line error naming it."""
        if options is not None and "weights" in fields and "model_key" not in fields:
            fields["model_key"] = None   # other weights name another network
        return validate.make_options(cls, options, fields, "shot")

    @property
    def load_settings(self) -> LoadSettings:
        return LoadSettings(self.weights, self.device, self.allow_network, self.precision)


def model_key(weights: str | None) -> str:
    """Names the network for the cache: an absolute path, a hub id, or the default."""
    if not weights:
        return "default"
    return os.path.abspath(weights) if os.path.exists(weights) else str(weights)


def _frames(frames: Any, what: str) -> tuple[int, ...] | None:
    if frames is None:
        return None
    try:
        out = tuple(int(f) for f in frames)
    except (TypeError, ValueError):
        raise AddonError(f"{what} must be frame numbers (1 or more), got {frames!r}") from None
    if not out or min(out) < 1:
        raise AddonError(f"{what} must be frame numbers (1 or more), got {frames!r}")
    return out


def _max_vertices(value: Any) -> int:
    count = validate.check_count(value, "max vertices", minimum=4)
    return DEFAULT_MAX_VERTICES if count is None else count
