"""A minimal OpenEXR reader for the files this generator writes: uncompressed scanline images,
single-part or multi-part (Blender 5.0 writes one part per render layer/pass, 4.2 one part with all
channels). numpy only, so the dataset side never needs OpenImageIO.
"""
from __future__ import annotations

import struct

import numpy as np

from unik3d_blender.errors import AddonError

_MAGIC = 20000630
_DTYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
_MULTIPART = 0x1000
_TILED = 0x200


def _cstr(buf: bytes, pos: int) -> tuple[str, int]:
    end = buf.index(b"\0", pos)
    return buf[pos:end].decode("latin-1"), end + 1


def _channels(value: bytes) -> list[tuple[str, int]]:
    out, pos = [], 0
    while value[pos] != 0:
        name, pos = _cstr(value, pos)
        (ptype,) = struct.unpack_from("<i", value, pos)
        out.append((name, ptype))
        pos += 16  # pixel type, pLinear + 3 reserved bytes, x/y sampling
    return out


def _header(buf: bytes, pos: int) -> tuple[dict, int]:
    attrs = {}
    while buf[pos] != 0:
        name, pos = _cstr(buf, pos)
        _type, pos = _cstr(buf, pos)
        (size,) = struct.unpack_from("<i", buf, pos)
        pos += 4
        attrs[name] = buf[pos:pos + size]
        pos += size
    return attrs, pos + 1


def read_exr(path: str) -> dict[str, np.ndarray]:
    """All channels of an uncompressed scanline EXR as float32 (H, W) arrays, top row first."""
    with open(path, "rb") as fh:
        buf = fh.read()
    if len(buf) < 8 or struct.unpack_from("<i", buf, 0)[0] != _MAGIC:
        raise AddonError(f"{path}: not an OpenEXR file")
    (version,) = struct.unpack_from("<i", buf, 4)
    if version & _TILED:
        raise AddonError(f"{path}: tiled EXR is not supported (write scanlines)")
    multipart = bool(version & _MULTIPART)
    pos, headers = 8, []
    while True:
        attrs, pos = _header(buf, pos)
        headers.append(attrs)
        if not multipart or buf[pos] == 0:
            pos += 1 if multipart else 0
            break
    out: dict[str, np.ndarray] = {}
    parts = []
    for attrs in headers:
        if attrs["compression"][0] != 0:
            raise AddonError(f"{path}: compressed EXR is not supported (write with codec NONE)")
        x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"])
        chans = _channels(attrs["channels"])
        width, height = x1 - x0 + 1, y1 - y0 + 1
        parts.append((chans, width, height, y0))
    for chans, width, height, y0 in parts:
        offsets = np.frombuffer(buf, "<u8", count=height, offset=pos)
        pos += 8 * height
        planes = {name: np.empty((height, width), np.float32) for name, _ in chans}
        head = 12 if multipart else 8  # [part number] y, byte count
        for off in offsets:
            off = int(off)
            (y,) = struct.unpack_from("<i", buf, off + head - 8)
            row, cur = y - y0, off + head
            for name, ptype in chans:
                dt = _DTYPES[ptype]
                planes[name][row] = np.frombuffer(buf, dt, count=width, offset=cur)
                cur += dt.itemsize * width
        out.update(planes)
    return out
