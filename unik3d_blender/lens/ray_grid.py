"""The network-resolution ray map and the official resize to the photo's size (numpy only).

UniK3D predicts its rays on the network grid (at most ~0.6 MP). The official output at the
photo's size is that map bilinearly resized (torch `interpolate`, align_corners=False) to the
*padded* size, cropped by the paddings and renormalised. So a full-size pixel (row i, col j) sits
at padded position (i + top, j + left), and its source position on the network grid, in texel
units with texel centres at k + 0.5, is

    x = (j + left + 0.5) · Wn / Wp        (y likewise with top, Hn, Hp)

clamped to the first/last texel centre at the borders, exactly as torch clamps. The exact camera
rig's OSL shader does the same lookup on the stored network map, so the .blend keeps ~0.6 MP of
rays instead of the photo's 12 MP.

Nothing here imports bpy (or anything of this package above `errors`).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ..errors import AddonError


def padded_size(height: int, width: int, paddings: Sequence[int]) -> tuple[int, int]:
    """(Hp, Wp) of a photo of height × width with paddings (left, right, top, bottom)."""
    left, right, top, bottom = (int(p) for p in paddings)
    return height + top + bottom, width + left + right


def check_net_map(net_rays, paddings, height: int, width: int, where: str = "prediction"):
    """The network ray map as (Hn, Wn, 3) float32 and the paddings as 4 ints, or AddonError."""
    arr = np.asarray(net_rays)
    if arr.ndim != 3 or arr.shape[2] != 3 or min(arr.shape[:2]) < 1:
        raise AddonError(f"{where}: net_rays must be an (Hn, Wn, 3) array, got shape {arr.shape}")
    pads = np.asarray(paddings).reshape(-1)
    if pads.size != 4 or not np.all(np.isfinite(pads)) or np.any(pads < 0) or np.any(pads != np.rint(pads)):
        raise AddonError(f"{where}: paddings must be 4 whole numbers ≥ 0 (left, right, top, bottom), "
                         f"got {pads.tolist()}")
    return (np.ascontiguousarray(arr, dtype=np.float32),
            tuple(int(p) for p in pads))


def source_positions(n_out: int, offset: int, n_padded: int, n_src: int,
                     where: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For output pixels 0..n_out-1 (or the pixel coordinates `where`, centres at +0.5) of a
    side padded by `offset` before it to `n_padded`, resized from `n_src` texels: the two source
    texels and the weight of the second, as torch's bilinear align_corners=False computes them."""
    # float32 arithmetic in torch's order, so that the texel weights round as the official ones.
    f32 = np.float32
    if where is None:
        padded = np.arange(n_out, dtype=np.float32) + f32(offset) + f32(0.5)
    else:
        padded = (np.asarray(where, np.float64) + offset).astype(np.float32)
    src = (f32(n_src) / f32(n_padded)) * padded - f32(0.5)
    src = np.clip(src, f32(0.0), f32(n_src - 1))
    i0 = np.minimum(np.floor(src).astype(np.int64), n_src - 1)
    i1 = np.minimum(i0 + 1, n_src - 1)
    return i0, i1, (src - i0).astype(np.float32)


def upsample_rays(net_rays, paddings, height: int, width: int, *, rows: np.ndarray | None = None,
                  cols: np.ndarray | None = None, normalise: bool = True) -> np.ndarray:
    """The official full-size rays (height × width, or at the pixel coordinates `rows` × `cols`
    with centres at +0.5) from the network map: bilinear, cropped, renormalised. float32."""
    net, pads = check_net_map(net_rays, paddings, height, width)
    left, _, top, _ = pads
    hp, wp = padded_size(height, width, pads)
    hn, wn = net.shape[:2]
    y0, y1, wy = source_positions(height, top, hp, hn, rows)
    x0, x1, wx = source_positions(width, left, wp, wn, cols)
    # Separable: rows first (a thin (H, Wn) intermediate), then columns.
    tall = net[y0] * (1.0 - wy)[:, None, None] + net[y1] * wy[:, None, None]
    out = tall[:, x0] * (1.0 - wx)[None, :, None] + tall[:, x1] * wx[None, :, None]
    if normalise:
        norm = np.sqrt(np.einsum("...i,...i->...", out, out))
        out /= np.maximum(norm, 1e-5)[..., None]
    return out
