"""What an image file's first bytes say: its format and size, read from the header alone (no
decoding, no bpy, no Pillow), so that a list of photos can be checked in a moment before any
work starts. A file that claims to be one of the formats the worker reads (by its ending or by
its first bytes) but whose header is not one is refused by name; a file in another format is
left for the worker to judge (Pillow reads more formats than the ones checked here).
"""
from __future__ import annotations

import os
import struct

from ..errors import AddonError

_NAMES = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG", ".bmp": "BMP", ".tif": "TIFF", ".tiff": "TIFF",
          ".webp": "WebP", ".tga": "TGA"}
_HEAD = 64 * 1024          # enough for every header below but a JPEG's (which is walked by seeking)
UNKNOWN = (-1, -1)         # a sound header that does not say the size where it starts (TIFF)


def _png(head: bytes) -> tuple[int, int] | None:
    if head[8:16] != b"\x00\x00\x00\x0dIHDR" or len(head) < 24:
        return None
    return struct.unpack(">II", head[16:24])


def _gif(head: bytes) -> tuple[int, int] | None:
    return struct.unpack("<HH", head[6:10]) if len(head) >= 10 else None


def _bmp(head: bytes) -> tuple[int, int] | None:
    if len(head) < 26:
        return None
    size = struct.unpack("<I", head[14:18])[0]
    if size == 12:
        return struct.unpack("<HH", head[18:22])
    if size < 40:
        return None
    w, h = struct.unpack("<ii", head[18:26])
    return w, abs(h)


def _webp(head: bytes) -> tuple[int, int] | None:
    if head[12:16] not in (b"VP8 ", b"VP8L", b"VP8X") or len(head) < 30:
        return None
    if head[12:16] == b"VP8X":
        return (int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1)
    if head[12:16] == b"VP8L":
        bits = int.from_bytes(head[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    return (struct.unpack("<H", head[26:28])[0] & 0x3FFF, struct.unpack("<H", head[28:30])[0] & 0x3FFF)


def _tiff(head: bytes) -> tuple[int, int] | None:
    order = "<" if head[:2] == b"II" else ">"
    first = struct.unpack(order + "I", head[4:8])[0] if len(head) >= 8 else 0
    # Width and height sit in the first directory, which may lie anywhere in the file: only its
    # offset is checked here (the worker reads the rest).
    return UNKNOWN if first >= 8 else None


def _tga(head: bytes) -> tuple[int, int] | None:
    if len(head) < 18 or head[1] not in (0, 1) or head[2] not in (1, 2, 3, 9, 10, 11) \
            or head[16] not in (8, 15, 16, 24, 32):
        return None
    return struct.unpack("<HH", head[12:16])


def _jpeg(f) -> tuple[int, int] | None:
    """Walk the markers to the first frame header (SOFn), seeking over each segment."""
    f.seek(2)
    while True:
        byte = f.read(1)
        while byte == b"\xff":              # fill bytes before a marker
            byte = f.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker in (0x01, *range(0xD0, 0xD8)):   # markers without a segment
            continue
        length = f.read(2)
        if len(length) < 2 or struct.unpack(">H", length)[0] < 2:
            return None
        size = struct.unpack(">H", length)[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            frame = f.read(5)
            if len(frame) < 5:
                return None
            h, w = struct.unpack(">HH", frame[1:5])
            return w, h
        if marker in (0xD9, 0xDA):          # end of image or start of scan before any frame
            return None
        f.seek(size - 2, os.SEEK_CUR)


def _kind(head: bytes) -> str | None:
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return "PNG"
    if head.startswith(b"\xff\xd8\xff"):
        return "JPEG"
    if head[:6] in (b"GIF87a", b"GIF89a"):
        return "GIF"
    if head.startswith(b"BM"):
        return "BMP"
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return "TIFF"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "WebP"
    return None


def check_header(path: str | os.PathLike) -> tuple[int, int] | None:
    """(width, height) from the header of an image file (`UNKNOWN` where the header does not
    start with it), None for a format not checked here (the worker decides); AddonError, naming
    the file, for one whose header is not what its ending or its first bytes claim, or that
    claims no pixels."""
    path = os.fspath(path)
    claimed = _NAMES.get(os.path.splitext(path)[1].lower())
    try:
        with open(path, "rb") as f:
            head = f.read(_HEAD)
            kind = _kind(head)
            if kind is None and claimed == "TGA":
                kind = "TGA"
            if kind is None:
                if claimed is None:
                    return None
                raise AddonError(f"{path}: not a {claimed} image (its first bytes are not an image's)")
            size = _jpeg(f) if kind == "JPEG" else {"PNG": _png, "GIF": _gif, "BMP": _bmp, "TIFF": _tiff,
                                                    "WebP": _webp, "TGA": _tga}[kind](head)
    except OSError as exc:
        raise AddonError(f"{path}: cannot read ({exc.strerror})") from None
    except struct.error:
        size = None
    if size is None:
        raise AddonError(f"{path}: broken {kind} image (its header is cut short or damaged)")
    if size != UNKNOWN and min(size) <= 0:
        raise AddonError(f"{path}: the {kind} header claims {size[0]}×{size[1]} pixels")
    return int(size[0]), int(size[1])
