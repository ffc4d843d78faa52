"""Every choice a run offers, spelled once: the value scripts and the command lines use, and the
label and tooltip the UI shows.

`check(value, CHOICES, what)` turns any capitalisation into the choice's value or raises one
line; `values(CHOICES)` is the command line's list; `enum_items(CHOICES)` is the list a Blender
`EnumProperty` takes (identifiers as Blender files already store them). No bpy here: the command
lines check their arguments with these before Blender is loaded.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .errors import AddonError


@dataclass(frozen=True)
class Choice:
    value: str
    label: str
    description: str


@dataclass(frozen=True)
class Choices:
    items: tuple[Choice, ...]
    # Blender enum identifiers are the values upper-cased (as the add-on has always stored them).
    upper_identifiers: bool = False

    def __iter__(self):
        return iter(self.items)


OUTPUTS = Choices((
    Choice("mesh", "Mesh", "A mesh over the pixels"),
    Choice("points", "Points", "A point cloud, one point per pixel"),
    Choice("camera", "Camera", "A camera fitted to the predicted rays"),
    Choice("rays", "Ray Fan", "A wire object showing a sparse grid of the predicted rays out to the "
                              "median distance (viewport only)"),
))
DEFAULT_OUTPUTS = ("mesh", "points", "camera")

PRECISION = Choices((
    Choice("exact", "Exact", "Full fp32 precision on every device (the reference numbers)"),
    Choice("fast", "Fast", "bf16 on CPUs with AMX / AVX-512-BF16, fp16 on CUDA and Metal; slightly "
                           "different numbers. Runs exact, with a note, where the hardware lacks it"),
))

EXACT_RIG = Choices((
    Choice("AUTO", "Auto", "The exact OSL camera when no parametric Blender camera reproduces the "
                           "predicted rays (Blender 4.5+, Cycles)"),
    Choice("ALWAYS", "Always", "Always build the exact OSL camera rig (Blender 4.5+, Cycles)"),
    Choice("NEVER", "Never", "Only the fitted parametric camera (EEVEE, Workbench, any Blender)"),
))

# How a new rig is placed (layout/): standing on the floor found in the prediction, or level.
ALIGN = Choices((
    Choice("auto", "Auto", "Stand the rig on the floor when one is found, else keep it level"),
    Choice("floor", "Floor", "Stand the rig on the floor found in the prediction (world Z = 0)"),
    Choice("level", "Level", "The camera level at the origin, looking along +Y"),
), upper_identifiers=True)

# A shot's frame-to-frame scale (and lens) smoothing (video/stabilise.py).
STABILISE = Choices((
    Choice("off", "Off", "Each frame's distances as predicted"),
    Choice("scale", "Scale", "Align each frame's distance scale to its neighbours (steadier set; the "
                             "factors are stored on the shot)"),
    Choice("scale+lens", "Scale and Lens", "Also smooth the per-frame lens over time (not with Lock Lens)"),
))

# The world frame of the files handed to other packages (passes, USD): Blender's Z up, or the
# Y up of Maya, Houdini and Nuke (Alembic files are always Y up: Blender's exporter converts).
UP_AXIS = Choices((
    Choice("Z", "Z Up", "As in Blender (and 3ds Max, Unreal)"),
    Choice("Y", "Y Up", "As in Maya, Houdini and Nuke"),
))

DEVICE = Choices((
    Choice("cpu", "CPU", "Run the network on the CPU (works everywhere, slowest)"),
    Choice("cuda", "CUDA", "NVIDIA GPU through CUDA (needs a CUDA build of torch)"),
    Choice("mps", "Metal", "Apple GPU through Metal Performance Shaders"),
))

# Which torch build the managed runtime installs (worker/runtime/torch_build.py).
TORCH_BUILD = Choices((
    Choice("auto", "Auto", "The CUDA build matching your NVIDIA driver, else the CPU build (Metal on "
                           "Apple silicon)"),
    Choice("cpu", "CPU", "The CPU build of torch (smallest download)"),
    Choice("cuda", "CUDA", "A CUDA build of torch for NVIDIA GPUs"),
))

# The official checkpoints on Hugging Face (`lpiccinelli/unik3d-<value>`).
HUB_VARIANT = Choices((
    Choice("vits", "ViT-S", "Small: fastest, 142 MB download"),
    Choice("vitb", "ViT-B", "Base: 469 MB download"),
    Choice("vitl", "ViT-L", "Large: most accurate, 1.44 GB download"),
))


def values(choices: Choices) -> tuple[str, ...]:
    return tuple(c.value for c in choices)


def enum_items(choices: Choices) -> tuple[tuple[str, str, str], ...]:
    """(identifier, label, description) items for a Blender EnumProperty."""
    return tuple((c.value.upper() if choices.upper_identifiers else c.value, c.label, c.description)
                 for c in choices)


def from_identifier(identifier: str, choices: Choices) -> str:
    """The value behind a Blender enum identifier of `enum_items(choices)`."""
    return check(identifier, choices, "choice")


def spelled(choices: Choices) -> str:
    """"a, b or c", as a message lists them."""
    words = [v.lower() for v in values(choices)]
    return ", ".join(words[:-1]) + f" or {words[-1]}" if len(words) > 1 else words[0]


def check(value: Any, choices: Choices, what: str) -> str:
    """The choice's value for `value` in any capitalisation (surrounding spaces ignored), else
    AddonError "<what> must be a, b or c, got ..."."""
    if isinstance(value, str):
        wanted = value.strip().lower()
        for c in choices:
            if c.value.lower() == wanted:
                return c.value
    raise AddonError(f"{what} must be {spelled(choices)}, got {value!r}")
