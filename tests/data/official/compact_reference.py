"""Writes `case_v_compact.npz` from the official reference case (`case_v_ref.npz`, 25 MB).

    python tests/data/official/compact_reference.py PATH/TO/case_v_ref.npz

Kept whole: the outputs at input size, the input image, the camera and every small array.
Of each large intermediate only a fixed sample of 4,096 values is kept, with its shape and its
peak magnitude (the parity tests measure errors relative to that peak), which still names the
layer that broke at a sixteenth of the size.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

FULL = ("points", "rays", "depth", "distance", "confidence", "input_image")
SAMPLES = 4096
SMALL = 4096          # arrays with at most this many values are kept whole


def sample_indices(size: int, count: int = SAMPLES, seed: int = 0) -> np.ndarray:
    """The flat indices a compact reference keeps of an array with `size` values."""
    return np.sort(np.random.default_rng(seed).choice(size, size=min(count, size), replace=False))


def compact(ref: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in ref.items():
        if key in FULL or value.size <= SMALL:
            out[key] = value
            continue
        idx = sample_indices(value.size)
        out[f"{key}.shape"] = np.asarray(value.shape, np.int64)
        out[f"{key}.index"] = idx.astype(np.int32)
        out[f"{key}.values"] = value.reshape(-1)[idx]
        out[f"{key}.peak"] = np.asarray(np.abs(value).max(), value.dtype)
    return out


if __name__ == "__main__":
    source = Path(sys.argv[1])
    target = Path(__file__).with_name("case_v_compact.npz")
    np.savez_compressed(target, **compact(dict(np.load(source))))
    print(f"{target}: {target.stat().st_size / 1e6:.2f} MB")
