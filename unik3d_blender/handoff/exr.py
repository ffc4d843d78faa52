"""A small OpenEXR writer in numpy + zlib: one scanline part, named FLOAT or HALF channels, ZIP
compression (blocks of 16 lines), and typed header attributes (string, float, int, m44f, ...).

Why our own: Blender's image API saves RGBA only (a "multilayer" save of an image datablock
writes R, G, B, A and drops custom properties), its render-result and compositor outputs prefix
every channel with the view layer ("ViewLayer.Depth.Z") and write string metadata only, so none
of them can write a bare `Z` channel (what Nuke reads as depth.Z) or the `worldToCamera` /
`worldToNDC` matrices (m44f) that renderers put in the header. The file layout follows the
OpenEXR file-format document: magic, version, header, line offset table, chunks; channels stored
sorted by name, each line's channels one after the other.

Rows are written as given, top row first (EXR's y grows downwards). Channels come from a
function of a band of rows so that a 12 MP photo's dozen channels never all sit in memory at
once.
"""
from __future__ import annotations

import os
import struct
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import numpy as np

MAGIC = 20000630
VERSION = 2
_LONG_NAMES = 0x400
COMPRESSION_NONE, COMPRESSION_ZIP = 0, 3
LINES_PER_BLOCK = {COMPRESSION_NONE: 1, COMPRESSION_ZIP: 16}
HALF, FLOAT = 1, 2
_DTYPES = {HALF: np.dtype("<f2"), FLOAT: np.dtype("<f4")}

# A header attribute's value: (EXR type name, value). Types written: string, float, double, int,
# v2f, v3f, m44f (16 floats, Imath row-major), box2i.
Attribute = tuple[str, object]
# rows (y0, y1) → {channel name: (y1 − y0, W) array}
Bands = Callable[[int, int], Mapping[str, np.ndarray]]


@dataclass(frozen=True)
class Channel:
    name: str
    pixel_type: int = FLOAT          # HALF or FLOAT


def _attr(name: str, type_name: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + type_name.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _value(type_name: str, value: object) -> bytes:
    if type_name == "string":
        return str(value).encode("utf-8")
    if type_name == "float":
        return struct.pack("<f", float(value))
    if type_name == "double":
        return struct.pack("<d", float(value))
    if type_name == "int":
        return struct.pack("<i", int(value))
    if type_name in ("v2f", "v3f", "m44f"):
        flat = np.asarray(value, np.float32).reshape(-1)
        if flat.size != {"v2f": 2, "v3f": 3, "m44f": 16}[type_name]:
            raise ValueError(f"{type_name} attribute needs {type_name[1:-1]} values, got {flat.size}")
        return flat.astype("<f4").tobytes()
    if type_name == "box2i":
        return struct.pack("<4i", *(int(v) for v in value))
    raise ValueError(f"unsupported EXR attribute type {type_name!r}")


def _chlist(channels: Iterable[Channel]) -> bytes:
    out = b""
    for ch in channels:
        # pixel type, pLinear (0) + 3 reserved bytes, x and y sampling (1)
        out += ch.name.encode() + b"\0" + struct.pack("<iBxxxii", ch.pixel_type, 0, 1, 1)
    return out + b"\0"


def header(width: int, height: int, channels: list[Channel], compression: int,
           attributes: Mapping[str, Attribute]) -> bytes:
    """Magic, version and the header (required attributes, then `attributes`), ending in a 0."""
    window = (0, 0, width - 1, height - 1)
    body = b"".join((
        _attr("channels", "chlist", _chlist(channels)),
        _attr("compression", "compression", bytes([compression])),
        _attr("dataWindow", "box2i", _value("box2i", window)),
        _attr("displayWindow", "box2i", _value("box2i", window)),
        _attr("lineOrder", "lineOrder", b"\0"),          # increasing y
        _attr("pixelAspectRatio", "float", _value("float", 1.0)),
        _attr("screenWindowCenter", "v2f", _value("v2f", (0.0, 0.0))),
        _attr("screenWindowWidth", "float", _value("float", 1.0)),
        *(_attr(name, t, _value(t, v)) for name, (t, v) in sorted(attributes.items())),
    )) + b"\0"
    names = [c.name for c in channels] + list(attributes)
    flags = _LONG_NAMES if any(len(n) > 31 for n in names) else 0
    return struct.pack("<ii", MAGIC, VERSION | flags) + body


def zip_block(raw: bytes, level: int = 4) -> bytes:
    """OpenEXR's ZIP coding of one block: the bytes split into even and odd positions, then a
    running difference (+128), then zlib. The raw bytes when that is not smaller (the format
    says a chunk of the uncompressed size is stored as it is)."""
    data = np.frombuffer(raw, np.uint8)
    interleaved = np.concatenate((data[0::2], data[1::2]))
    delta = interleaved.copy()
    if delta.size > 1:
        delta[1:] = (interleaved[1:].astype(np.int16) - interleaved[:-1] + 384).astype(np.uint8)
    packed = zlib.compress(delta.tobytes(), level)
    return packed if len(packed) < len(raw) else raw


def write(path: str | os.PathLike, width: int, height: int, channels: list[Channel], bands: Bands,
          attributes: Mapping[str, Attribute] | None = None, compression: int = COMPRESSION_ZIP,
          level: int = 4, band_blocks: int = 4) -> None:
    """Write `path` (exactly that name: the caller stages it). `bands(y0, y1)` gives every
    channel's rows y0..y1−1 as (y1 − y0, width) arrays (`band_blocks` chunks at a time); values
    are cast to the channel's type. Chunks are compressed in threads (zlib releases the GIL)."""
    if width < 1 or height < 1:
        raise ValueError(f"an EXR needs at least one pixel, got {width}x{height}")
    channels = sorted(channels, key=lambda c: c.name.encode())
    if len({c.name for c in channels}) != len(channels):
        raise ValueError("two EXR channels have the same name")
    lines = LINES_PER_BLOCK[compression]
    starts = list(range(0, height, lines))
    head = header(width, height, channels, compression, attributes or {})
    step = lines * max(1, int(band_blocks))

    def chunks():
        for b0 in range(0, height, step):
            b1 = min(b0 + step, height)
            band = bands(b0, b1)
            rows = []
            for ch in channels:
                arr = np.asarray(band[ch.name])
                if arr.shape != (b1 - b0, width):
                    raise ValueError(f"channel {ch.name}: rows {b0}-{b1} have shape {arr.shape}, "
                                     f"expected {(b1 - b0, width)}")
                rows.append(np.ascontiguousarray(arr, _DTYPES[ch.pixel_type]).view(np.uint8))
            lines_bytes = np.concatenate(rows, axis=1)      # each line: its channels in turn
            for y0 in range(b0, b1, lines):
                yield y0, lines_bytes[y0 - b0: min(y0 + lines, b1) - b0].tobytes()

    def code(raw: bytes) -> bytes:
        return zip_block(raw, level) if compression == COMPRESSION_ZIP else raw

    workers = max(1, min(8, os.cpu_count() or 1))
    with open(path, "wb") as fh, ThreadPoolExecutor(max_workers=workers) as pool:
        fh.write(head)
        table_at = fh.tell()
        fh.write(b"\0" * (8 * len(starts)))
        offsets = []
        pending: deque = deque()

        def flush(keep: int) -> None:
            while len(pending) > keep:
                y0, job = pending.popleft()
                data = job.result()
                offsets.append(fh.tell())
                fh.write(struct.pack("<ii", y0, len(data)))
                fh.write(data)

        for y0, raw in chunks():
            pending.append((y0, pool.submit(code, raw)))
            flush(2 * workers)
        flush(0)
        fh.seek(table_at)
        fh.write(np.asarray(offsets, "<u8").tobytes())
