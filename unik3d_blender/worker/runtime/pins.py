"""The pinned package set of the inference runtime, read from `requirements.txt` beside this file.

That file is the only list of pins in the repository; the installer, `scripts/setup.sh` and CI all
read it. Its fingerprint (`pin_hash`) goes into a runtime's completion marker, so a runtime built
from other pins is known to be out of date.
"""
from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

from ...errors import AddonError

REQUIREMENTS = Path(__file__).resolve().parent / "requirements.txt"
# The extension root (blender_manifest.toml, model/, unik3d_blender/).
PROJECT_ROOT = Path(__file__).resolve().parents[3]

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([A-Za-z0-9.+!_-]+)$")


@dataclass(frozen=True)
class Pin:
    name: str
    version: str

    @property
    def key(self) -> str:
        """The normalised project name (PEP 503), so `huggingface_hub` and `huggingface-hub` match."""
        return re.sub(r"[-_.]+", "-", self.name).lower()

    def __str__(self) -> str:
        return f"{self.name}=={self.version}"


def requirements_path() -> Path:
    """The pin file in use: $UNIK3D_RUNTIME_REQUIREMENTS when set (another pin set, for testing a
    change before it ships), else the one shipped with the add-on."""
    override = os.environ.get("UNIK3D_RUNTIME_REQUIREMENTS", "").strip()
    return Path(override) if override else REQUIREMENTS


def read_pins(path: str | os.PathLike | None = None) -> list[Pin]:
    """The pins of a requirements file: one `name==version` a line, `#` comments.

    Only exact pins are accepted: a range would make two installs of the same add-on differ."""
    path = Path(path) if path is not None else requirements_path()
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise AddonError(f"cannot read the runtime's pin file {path}: {exc.strerror or exc}") from None
    pins: list[Pin] = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        match = _PIN.match(line.replace(" ", ""))
        if match is None:
            raise AddonError(f"{path}, line {number}: {line!r} is not an exact pin (name==version)")
        pins.append(Pin(match.group(1), match.group(2)))
    if not any(p.key == "torch" for p in pins):
        raise AddonError(f"{path}: no torch pin")
    return pins


def pin_hash(pins: list[Pin]) -> str:
    """A short fingerprint of a pin set, independent of order, comments and name spelling."""
    text = "\n".join(sorted(f"{p.key}=={p.version}" for p in pins))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def torch_version(pins: list[Pin]) -> str:
    return next(p.version for p in pins if p.key == "torch")


def extension_version() -> str:
    """The add-on's version from its manifest ("unknown" for a checkout without one)."""
    manifest = PROJECT_ROOT / "blender_manifest.toml"
    try:
        import tomllib
        with open(manifest, "rb") as handle:
            return str(tomllib.load(handle).get("version", "unknown"))
    except (OSError, ValueError, ImportError):
        return "unknown"
