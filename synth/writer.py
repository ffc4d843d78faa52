"""Writing one sample: RGB as PNG (numpy + zlib, no imaging library), arrays as compressed .npz,
the camera and scene facts as JSON."""
from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np

FORMAT = "unik3d-synth"
FORMAT_VERSION = 1


def write_png(path: str | Path, image: np.ndarray) -> None:
    """8-bit RGB PNG of an (H,W,3) uint8 array."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape[:2]
    rows = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    blob = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) \
        + chunk(b"IEND", b"")
    Path(path).write_bytes(blob)


def write_sample(out_dir: Path, name: str, arrays: dict, info: dict) -> None:
    write_png(out_dir / f"{name}.png", arrays["image"])
    np.savez_compressed(out_dir / f"{name}.npz", rays=arrays["rays"], distance=arrays["distance"],
                        depth=arrays["depth"], mask=arrays["mask"], object_index=arrays["object_index"])
    (out_dir / f"{name}.json").write_text(json.dumps(info, indent=1))


def write_meta(out_dir: Path, settings: dict, samples: list[dict], fmt: str = FORMAT,
               version: int = FORMAT_VERSION, list_key: str = "samples") -> None:
    """meta.json: settings and the index (`list_key`: samples, or a clip set's clips), merged with
    the entries already listed there (so `--start` can extend a set)."""
    path = out_dir / "meta.json"
    merged: dict[str, dict] = {}
    if path.exists():
        try:
            old = json.loads(path.read_text())
        except ValueError:
            old = {}
        if old.get("format") == fmt:
            merged = {e["id"]: e for e in old.get(list_key, [])}
    merged.update({e["id"]: e for e in samples})
    entries = [merged[k] for k in sorted(merged)]
    meta = {"format": fmt, "version": version, **settings, "count": len(entries), list_key: entries}
    tmp = out_dir / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(out_dir / "meta.json")
