"""Architecture description of a UniK3D network, from a config.json or from tensor shapes.

The official checkpoints come in three sizes. Everything the forward pass needs that
the state dict does not pin down (output taps, heads, shape constraints) lives here, so the
network modules take one `Arch` and nothing else.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

from .errors import UniK3DError


@dataclass(frozen=True)
class Arch:
    name: str                      # "vits" | "vitb" | "vitl" | a custom/demo name
    embed_dim: int                 # encoder width C
    depth: int                     # number of ViT blocks
    num_heads: int                 # encoder attention heads
    output_idx: tuple[int, ...]    # 1-based block outputs tapped (last of each slice)
    hidden_dim: int                # decoder width D
    decoder_heads: int = 8
    expansion: int = 4
    patch_size: int = 14
    pos_grid: int = 37             # side of the learned positional-embedding grid (518 / 14)
    use_norm: bool = True          # final encoder LayerNorm applied to every tap
    pixels_bounds: tuple[int, int] = (200_000, 600_000)
    ratio_bounds: tuple[float, float] = (0.5, 2.5)
    eps: float = 1e-6
    extra: Mapping[str, object] = field(default_factory=dict, compare=False, repr=False)


ARCHS: dict[str, Arch] = {
    "vits": Arch("vits", 384, 12, 6, (3, 6, 9, 12), 256),
    "vitb": Arch("vitb", 768, 12, 12, (3, 6, 9, 12), 384),
    "vitl": Arch("vitl", 1024, 24, 16, (6, 12, 18, 24), 512),
    # Not an official size: the ViT-Tiny-like layout of our own small (demo) models. Same tensor
    # names as the official ones, so it loads the same way (recognised from C, depth and D).
    "vitt": Arch("vitt", 192, 12, 3, (3, 6, 9, 12), 128),
}

_ENCODER_WIDTH = {"dinov2_vits14": 384, "dinov2_vitb14": 768, "dinov2_vitl14": 1024}


def default_output_idx(depth: int) -> tuple[int, ...]:
    step = depth // 4
    return tuple(step * (i + 1) for i in range(4))


def _named(embed_dim: int, depth: int, hidden_dim: int) -> str:
    for arch in ARCHS.values():
        if (arch.embed_dim, arch.depth, arch.hidden_dim) == (embed_dim, depth, hidden_dim):
            return arch.name
    return f"custom-c{embed_dim}-d{depth}-h{hidden_dim}"


def arch_from_shapes(shapes: Mapping[str, Sequence[int]], source: str = "checkpoint") -> Arch:
    """Infer the architecture from a {tensor name: shape} mapping (a state dict's shapes)."""
    try:
        pos = tuple(shapes["pixel_encoder.pos_embed"])
        adapter = tuple(shapes["pixel_decoder.input_adapter.input_adapters.0.weight"])
    except KeyError as exc:
        raise UniK3DError(f"{source}: not a UniK3D checkpoint (no tensor {exc.args[0]})") from None
    embed_dim = int(pos[-1])
    hidden_dim = int(adapter[0])
    grid = int(round((pos[1] - 1) ** 0.5))
    blocks = {int(k.split(".")[2]) for k in shapes if k.startswith("pixel_encoder.blocks.")}
    depth = max(blocks) + 1 if blocks else 0
    if depth < 4 or embed_dim % 64 and embed_dim % 32:
        raise UniK3DError(f"{source}: unsupported encoder (width {embed_dim}, {depth} blocks)")
    name = _named(embed_dim, depth, hidden_dim)
    if name in ARCHS:
        return ARCHS[name]
    heads = max(1, embed_dim // 64)
    return Arch(name, embed_dim, depth, heads, default_output_idx(depth), hidden_dim, pos_grid=grid)


def arch_from_config(config: Mapping, shapes: Mapping[str, Sequence[int]] | None = None,
                     source: str = "config.json") -> Arch:
    """Architecture from an official (or our own) config.json, cross-checked against shapes."""
    model = config.get("model", config)
    enc = model.get("pixel_encoder", {}) or {}
    dec = model.get("pixel_decoder", {}) or {}
    base = arch_from_shapes(shapes, source) if shapes is not None else None
    if base is None:
        width = enc.get("embed_dim") or _ENCODER_WIDTH.get(enc.get("name", ""))
        name = {384: "vits", 768: "vitb", 1024: "vitl"}.get(width)
        if name is None:
            raise UniK3DError(f"{source}: unknown encoder {enc.get('name')!r}")
        base = ARCHS[name]
    updates: dict[str, object] = {}
    if enc.get("output_idx"):
        updates["output_idx"] = tuple(int(i) for i in enc["output_idx"])
    if "use_norm" in enc:
        updates["use_norm"] = bool(enc["use_norm"])
    if enc.get("num_heads"):
        updates["num_heads"] = int(enc["num_heads"])
    if model.get("num_heads"):
        updates["decoder_heads"] = int(model["num_heads"])
    if model.get("expansion"):
        updates["expansion"] = int(model["expansion"])
    if dec.get("hidden_dim") and int(dec["hidden_dim"]) != base.hidden_dim:
        raise UniK3DError(f"{source}: hidden_dim {dec['hidden_dim']} does not match the "
                          f"weights ({base.hidden_dim})")
    shape = config.get("data", {}).get("shape_constraints") or model.get("shape_constraints")
    if shape:
        if "pixels_min" in shape and "pixels_max" in shape:
            updates["pixels_bounds"] = (int(shape["pixels_min"]), int(shape["pixels_max"]))
        if "ratio_bounds" in shape:
            updates["ratio_bounds"] = tuple(float(r) for r in shape["ratio_bounds"])
    if "eps" in config:
        updates["eps"] = float(config["eps"])
    arch = replace(base, **updates)
    if len(arch.output_idx) != 4 or max(arch.output_idx) > arch.depth:
        raise UniK3DError(f"{source}: output_idx {list(arch.output_idx)} does not fit "
                          f"{arch.depth} blocks")
    return arch
