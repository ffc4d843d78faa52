"""Frame lists as render farms write them: `7`, `1-44`, `3-3`, `1-130:2`, `1..10` and comma
lists (`1-3,5,7-20:2`, `9,10,20-24`); the sorted set of 1-based video frames.

The same grammar as model/frame_spec.py, which the worker side parses (the add-on never imports
`model`); tests/test_frame_spec.py holds both to one table of cases. A shot additionally needs
one run of frames at one step (its PC2 cache keys frames at a fixed rate): `shot_frames`.
"""
from __future__ import annotations

import re

from .. import validate
from ..errors import AddonError

_ITEM = re.compile(r"(\d+)(?:\s*(?:-|\.\.)\s*(\d+)(?:\s*:\s*(\d+))?)?")


def echo(text: str, limit: int = 40) -> str:
    """The user's frame list quoted in a message, cut short when long."""
    return repr(text if len(text) <= limit else text[:limit - 1] + "…")


def parse(text: str, what: str = "--frames") -> list[int]:
    """The sorted frame numbers of `text`; AddonError (one line naming `what`) when malformed."""
    if not isinstance(text, str) or not text.strip():
        raise AddonError(f"{what}: no frames given (expected e.g. 1-100, 3-3 or 1-10,20-30)")
    frames: set[int] = set()
    for part in text.split(","):
        item = part.strip()
        m = _ITEM.fullmatch(item)
        if not m:
            raise AddonError(f"{what} {echo(text)}: expected A-B, A-B:STEP or a comma list of them "
                             f"(1-based frame numbers, e.g. 1-100 or 1-10,20-30); {item!r} is not")
        first = int(m.group(1))
        last = first if m.group(2) is None else int(m.group(2))
        every = 1 if m.group(3) is None else int(m.group(3))
        if first < 1 or last < first or every < 1:
            raise AddonError(f"{what} {echo(text)}: expected 1 <= A <= B and a step of 1 or more ({item!r})")
        frames.update(range(first, last + 1, every))
    return sorted(frames)


def runs(frames: list[int], step: int = 1) -> list[tuple[int, int]]:
    """Runs (first, last) of sorted frames that follow each other `step` apart."""
    out: list[tuple[int, int]] = []
    for n in frames:
        if out and n == out[-1][1] + step:
            out[-1] = (out[-1][0], n)
        else:
            out.append((n, n))
    return out


def format_frames(frames: list[int], limit: int | None = None) -> str:
    """`1-3,5,7-9` for [1, 2, 3, 5, 7, 8, 9]: how messages and job parameters name frames; with
    `limit`, the first `limit` runs and how many frames there are in all (a message stays short)."""
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs(sorted(set(frames)))]
    if limit is not None and len(parts) > limit:
        return ",".join(parts[:limit]) + f",… ({len(set(frames))} frames)"
    return ",".join(parts)


def format_shot(frames: list[int], step: int = 1) -> str:
    """A shot's frames as one range: `1-130`, or `1-129:2` every second frame."""
    if len(frames) == 1:
        return str(frames[0])
    return f"{frames[0]}-{frames[-1]}" + (f":{step}" if step > 1 else "")


def shot_frames(text: str, step: int | None = None, what: str = "--frames") -> tuple[list[int], int]:
    """(frames, step) of a shot: every `step`-th frame from the first to the last of `text`
    (`--frames 1-100 --step 2`), or without a step the run `text` gives (`1-130:2`, `1-44,45-87`).
    All of those frames must be in `text`: a gap is refused, naming the frames it leaves out."""
    step = validate.check_count(step, "frame step", unit="frames")
    frames = parse(text, what)
    if step is None:
        step = min((b - a for a, b in zip(frames, frames[1:])), default=1)
    want = list(range(frames[0], frames[-1] + 1, step))
    missing = sorted(set(want) - set(frames))
    if missing:
        every = f" (every {step} frames)" if step > 1 else ""
        which = f"frame {missing[0]} is" if len(missing) == 1 else f"frames {format_frames(missing, 6)} are"
        raise AddonError(f"{what} {echo(text)}: a shot is one run of frames{every}, and {which} "
                         "missing from it")
    return want, step
