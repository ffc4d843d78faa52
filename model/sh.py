"""Real spherical harmonics of degree 1..3 on unit vectors.

Condon-Shortley phase, index n(n+1)+m, the constant Y0 dropped. The terms are written exactly as
the official code evaluates them (fp32, term by term) so the ray field matches bit-closely.
"""
from __future__ import annotations

import torch


def sh_basis_deg3(d: torch.Tensor) -> torch.Tensor:
    """(..., 3) unit directions -> (..., 15) basis values Y_1..Y_15."""
    x, y, z = d.unbind(-1)
    x2, y2, z2 = x * x, y * y, z * z
    xy, yz, xz = x * y, y * z, x * z
    return torch.stack([
        -0.48860251190292 * y,
        0.48860251190292 * z,
        -0.48860251190292 * x,
        1.09254843059208 * xy,
        -1.09254843059208 * yz,
        0.94617469575756 * z2 - 0.31539156525252,
        -1.09254843059208 * xz,
        0.54627421529604 * (x2 - y2),
        -0.590043589926644 * y * (3.0 * x2 - y2),
        2.89061144264055 * xy * z,
        0.304697199642977 * y * (1.5 - 7.5 * z2),
        1.24392110863372 * z * (1.5 * z2 - 0.5) - 0.497568443453487 * z,
        0.304697199642977 * x * (1.5 - 7.5 * z2),
        1.44530572132028 * z * (x2 - y2),
        -0.590043589926644 * x * (x2 - 3.0 * y2),
    ], dim=-1)
