"""UniK3D (CVPR 2025) in PyTorch: metric 3D and per-pixel rays for any camera from one image.

`load(...)` returns a predictor; see docs/ARCHITECTURE.md for the contract.
"""
from .errors import UniK3DError

__all__ = ["UniK3DError", "load"]


def load(weights=None, device: str = "cpu", allow_network: bool = False, progress=None,
         precision: str = "exact"):
    """Load weights and return a `model.predictor.Predictor` (torch is imported here, lazily).

    precision: "exact" (fp32, the default) or "fast" (bf16 / fp16 where the hardware has it)."""
    from .predictor import load as _load
    return _load(weights, device=device, allow_network=allow_network, progress=progress,
                 precision=precision)
