"""Deterministic fixture weights for a UniK3D checkpoint manifest (`tests/data/official/keys_*.json`).

Not a trained model: O(1)-scaled values in which every branch (layer scales, attention, the SH
heads) matters, so a wrong layer shows in the outputs. Each tensor comes from a generator of its
own, seeded from its name, so the values depend only on the manifest; the official reference
case in `tests/data/official/` was made with exactly these weights.

    python tests/fixture_weights.py tests/data/official/keys_vits.json out.safetensors
"""
from __future__ import annotations

import json
import math
import sys
import zlib
from pathlib import Path

import torch

OFFICIAL = Path(__file__).resolve().parent / "data" / "official"
# Learned positional tables and tokens: drawn wider than a weight matrix.
_TOKENS = ("pos_embed", "cls_token", "latents_pos", "level_embeds", "register_tokens", "mask_token")


def manifest(arch: str) -> dict[str, list[int]]:
    """Tensor name → shape of the official checkpoint of 'vits', 'vitb' or 'vitl'."""
    return json.loads((OFFICIAL / f"keys_{arch}.json").read_text())


def fixture_tensor(name: str, shape: tuple[int, ...]) -> torch.Tensor:
    gen = torch.Generator().manual_seed(zlib.crc32(name.encode()) + 7)
    if name.endswith("gamma"):                      # layer scales in [0.5, 1]
        return 0.5 + 0.5 * torch.rand(shape, generator=gen)
    if name.endswith(".bias"):
        return 0.02 * torch.randn(shape, generator=gen)
    if any(token in name for token in _TOKENS):
        return 0.5 * torch.randn(shape, generator=gen)
    if len(shape) == 1:                             # norm weights around 1
        return 1.0 + 0.1 * torch.randn(shape, generator=gen)
    # Unit-variance outputs: divide by the fan-in (the decoder's 4-D projection weights are
    # stored input-channels first).
    if "process_features" in name and len(shape) == 4:
        fan_in = shape[0]
    else:
        fan_in = math.prod(shape[1:])
    return torch.randn(shape, generator=gen) / fan_in ** 0.5


def fixture_state_dict(shapes: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    return {name: fixture_tensor(name, tuple(shape)).contiguous() for name, shape in shapes.items()}


def write_fixture(arch_or_manifest: str, path: str | Path) -> Path:
    """Writes the fixture checkpoint of an architecture ('vits', ...) or manifest file to `path`."""
    from safetensors.torch import save_file
    source = Path(arch_or_manifest)
    shapes = json.loads(source.read_text()) if source.suffix == ".json" else manifest(arch_or_manifest)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(fixture_state_dict(shapes), str(path))
    return path


if __name__ == "__main__":
    write_fixture(sys.argv[1], sys.argv[2])
