"""Which torch build fits this machine, decided without importing torch.

`decide()` is a pure function of (platform, machine, NVIDIA driver version, user choice) and is
what the tests pin down; `detect()` gathers those facts from the running system (the driver from
`nvidia-smi` or /proc/driver/nvidia/version, never from torch, which Blender's process must not
load and which is not installed yet anyway).
"""
from __future__ import annotations

import os
import platform
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass

from ... import choices
from ...errors import AddonError

PYTORCH_INDEX = "https://download.pytorch.org/whl"
CHOICES = choices.values(choices.TORCH_BUILD)

# The CUDA builds published for the pinned torch, newest first, with the oldest driver each needs
# (the driver that shipped with that CUDA toolkit release: Linux, Windows). A driver newer than the
# newest row still takes the newest build, as NVIDIA drivers run older CUDA runtimes. Review this
# table whenever the torch pin in requirements.txt moves: it lists the variants PyTorch builds for
# that release (cu126, cu128 and cu130 follow the pattern of the 2.9 series).
CUDA_VARIANTS: tuple[tuple[str, tuple[int, ...], tuple[int, ...]], ...] = (
    ("cu130", (580, 65, 6), (580, 88)),
    ("cu128", (570, 26), (570, 65)),
    ("cu126", (560, 28, 3), (560, 76)),
)


@dataclass(frozen=True)
class TorchBuild:
    """What to ask pip for: `requirement` (e.g. "torch==2.13.0+cu128"), optionally from
    `index_url` (given to pip as an extra index, so the user's own index keeps serving the rest);
    `fallback_index_url`: tried only if pip finds no matching distribution with the user's
    configuration alone. `label` is what the preferences and the marker show."""
    requirement: str
    label: str
    index_url: str | None = None
    fallback_index_url: str | None = None
    note: str = ""


def parse_driver_version(text: str | None) -> tuple[int, ...] | None:
    """"570.124.06" → (570, 124, 6); None for nothing usable."""
    if not text:
        return None
    match = re.search(r"(\d+)\.(\d+)(?:\.(\d+))?", text)
    if match is None:
        return None
    return tuple(int(g) for g in match.groups() if g is not None)


def _fmt(version: tuple[int, ...]) -> str:
    """NVIDIA's spelling: 560.28.03, 570.26."""
    return ".".join([str(version[0])] + [f"{part:02d}" for part in version[1:]])


def _index(variant: str, mirror: str | None) -> str:
    return f"{(mirror or PYTORCH_INDEX).rstrip('/')}/{variant}"


def decide(system: str, machine: str, driver: str | tuple[int, ...] | None, choice: str = "auto",
           torch_version: str = "2.13.0", mirror: str | None = None) -> TorchBuild:
    """The torch build for a machine.

    `system`: platform.system() ("Linux", "Windows", "Darwin"); `machine`: platform.machine();
    `driver`: the NVIDIA driver version ("570.124.06") or None; `choice`: auto | cpu | cuda;
    `mirror`: a PyTorch index mirror replacing download.pytorch.org/whl. AddonError for a machine
    no build exists for."""
    if choice not in CHOICES:
        raise AddonError(f"torch build {choice!r}: choose auto, cpu or cuda")
    machine = machine.lower()
    version = parse_driver_version(driver) if isinstance(driver, str) else driver
    if system == "Darwin":
        if machine not in ("arm64", "aarch64"):
            raise AddonError(f"torch {torch_version} has no build for Intel Macs (macOS {machine}): "
                             "use a Mac with Apple silicon, or a custom interpreter")
        if choice == "cuda":
            raise AddonError("CUDA builds of torch do not exist for macOS: choose auto or cpu")
        # PyPI's macOS wheel is the one build there is; it runs on the CPU and on Metal (MPS).
        return TorchBuild(f"torch=={torch_version}", "default (CPU + Metal)")
    if system not in ("Linux", "Windows"):
        raise AddonError(f"no torch build is known for {system} {machine}: use a custom interpreter")
    cpu = TorchBuild(f"torch=={torch_version}+cpu", "CPU",
                     fallback_index_url=_index("cpu", mirror))
    if system == "Linux" and machine in ("aarch64", "arm64"):
        # PyPI's Linux ARM wheel is already the CPU build (CUDA on ARM means Jetson/Grace, whose
        # torch comes from NVIDIA, not from here).
        cpu = TorchBuild(f"torch=={torch_version}", "CPU")
        if choice == "cuda":
            raise AddonError("this add-on installs no CUDA torch for Linux ARM: use a custom interpreter")
        return cpu
    if choice == "cpu":
        return cpu
    windows = system == "Windows"
    if version is None:
        if choice == "cuda":
            # Asked for explicitly (a node whose driver comes later): the newest build.
            variant = CUDA_VARIANTS[0][0]
            return TorchBuild(f"torch=={torch_version}+{variant}", f"CUDA ({variant})",
                              index_url=_index(variant, mirror),
                              note="no NVIDIA driver found: the newest CUDA build was chosen")
        return cpu
    for variant, linux_min, windows_min in CUDA_VARIANTS:
        if version >= (windows_min if windows else linux_min):
            return TorchBuild(f"torch=={torch_version}+{variant}", f"CUDA ({variant})",
                              index_url=_index(variant, mirror))
    oldest = _fmt(CUDA_VARIANTS[-1][2] if windows else CUDA_VARIANTS[-1][1])
    found = driver.strip() if isinstance(driver, str) else _fmt(version)
    if choice == "cuda":
        raise AddonError(f"NVIDIA driver {found} is too old for torch {torch_version}'s CUDA builds "
                         f"(they need {oldest} or newer): update the driver, or choose cpu")
    return TorchBuild(cpu.requirement, cpu.label, fallback_index_url=cpu.fallback_index_url,
                      note=f"NVIDIA driver {found} is older than {oldest}: using the CPU build "
                           "(update the driver for the GPU)")


# -- the facts of this machine ---------------------------------------------------------------------
def nvidia_driver_version(timeout: float = 10.0) -> str | None:
    """The installed NVIDIA driver's version, or None: nvidia-smi if it is on PATH, else the
    kernel module's own report on Linux. Never raises."""
    smi = shutil.which("nvidia-smi")
    if smi is None and sys.platform == "win32":
        candidate = os.path.join(os.environ.get("SystemRoot", r"C:\Windows"), "System32", "nvidia-smi.exe")
        smi = candidate if os.path.isfile(candidate) else None
    if smi is not None:
        try:
            out = subprocess.run([smi, "--query-gpu=driver_version", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=timeout)
            if out.returncode == 0:
                first = out.stdout.strip().splitlines()
                if first and parse_driver_version(first[0]):
                    return first[0].strip()
        except (OSError, subprocess.SubprocessError):
            pass
    try:
        with open("/proc/driver/nvidia/version", encoding="utf-8", errors="replace") as handle:
            text = handle.read()
    except OSError:
        return None
    # "NVRM version: NVIDIA UNIX x86_64 Kernel Module  570.124.06  ..."
    match = re.search(r"Kernel Module\s+(\d+\.\d+(?:\.\d+)?)", text)
    return match.group(1) if match else None


def mirror_index() -> str | None:
    """$UNIK3D_TORCH_INDEX: a mirror of download.pytorch.org/whl (its cpu/, cu128/... folders)."""
    value = os.environ.get("UNIK3D_TORCH_INDEX", "").strip()
    return value or None


def detect(choice: str = "auto", torch_version: str = "2.13.0", mirror: str | None = None) -> TorchBuild:
    """`decide()` for the machine this runs on."""
    driver = None if choice == "cpu" else nvidia_driver_version()
    return decide(platform.system(), platform.machine(), driver, choice, torch_version,
                  mirror if mirror is not None else mirror_index())
