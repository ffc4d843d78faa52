"""Frame lists as render farms write them: `7`, `1-44`, `3-3`, `1-130:2`, `1..10`, and comma lists
of these (`1-3,5,7-20:2`, `9,10,20-24`).

OpenJD cuts a range into balanced chunks (`1-44, 45-87, 88-130`), gives one frame as `3-3` and a
stepped chunk as `1-33:2`; Flamenco's `frameChunker` cuts fixed-size chunks and merges runs into
`8-10,20-26` (and two frames into `9,10`); Blender writes `A..B`. The result is the sorted set
of frame numbers (1-based video frames); a frame given twice counts once.

The add-on parses the same grammar in `unik3d_blender/farm/frames.py` (it never imports this
package); tests/test_frame_spec.py holds both to one table of cases.
"""
from __future__ import annotations

import re

from .errors import UniK3DError

_ITEM = re.compile(r"(\d+)(?:\s*(?:-|\.\.)\s*(\d+)(?:\s*:\s*(\d+))?)?")


def _echo(text: str, limit: int = 40) -> str:
    return repr(text if len(text) <= limit else text[:limit - 1] + "…")


def parse(text: str, what: str = "--frames") -> list[int]:
    """The sorted frame numbers of `text`; UniK3DError (one line naming `what`) when malformed."""
    if not isinstance(text, str) or not text.strip():
        raise UniK3DError(f"{what}: no frames given (expected e.g. 1-100, 3-3 or 1-10,20-30)")
    frames: set[int] = set()
    for item in text.split(","):
        m = _ITEM.fullmatch(item.strip())
        if not m:
            raise UniK3DError(f"{what} {_echo(text)}: expected A-B, A-B:STEP or a comma list of them "
                              f"(1-based frame numbers, e.g. 1-100 or 1-10,20-30); {item.strip()!r} is not")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        step = int(m.group(3)) if m.group(3) is not None else 1
        if a < 1 or b < a or step < 1:
            raise UniK3DError(f"{what} {_echo(text)}: expected 1 <= A <= B and a step of 1 or more "
                              f"({item.strip()!r})")
        frames.update(range(a, b + 1, step))
    return sorted(frames)


def chunk(frames: list[int], start: int, size: int, count: int) -> list[int]:
    """`size` frames of `frames` from its `start`-th (1-based): a task of a job that cut the frame
    list into chunks with a plain range-step (`1-COUNT:SIZE`) instead of OpenJD's task chunking.
    `count` is the frame count the job was made for: a different one means the job's frames were
    edited without its chunk starts, and some frames would be skipped or done twice."""
    if len(frames) != count:
        raise UniK3DError(f"--frames gives {len(frames)} frames but the job's chunks were cut for "
                          f"{count} (--frame-count); write the job again")
    if size < 1 or not 1 <= start <= count:
        raise UniK3DError(f"--chunk-start {start} --chunk-size {size}: expected a start from 1 to "
                          f"{count} and a size of 1 or more")
    return frames[start - 1:start - 1 + size]
