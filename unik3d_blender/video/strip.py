"""Which video frame a Sequencer strip shows at each timeline frame, and how to show it on a texture.

A strip's content starts at `frame_start` (its first source frame sits there even when trimmed);
`frame_offset_start/end` trim what is shown to [frame_final_start, frame_final_end);
`animation_offset_start` drops source frames before the content. So timeline frame t shows the
1-based source frame  t − frame_start + 1 + animation_offset_start.
Blender 4.2 names the collection `sequences`, 5.0 `strips` (see `compat`).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import bpy

from .. import compat
from ..errors import AddonError


@dataclass
class Source:
    """A shot's footage and its timeline placement.

    `video` is a movie path or the list of an image sequence's files (frame N = N-th file).
    Timeline frame t shows source frame `t − offset` where `offset = frame_start − 1 − anim_offset`.
    `texture` says how an Image Texture node reproduces that mapping (see `texture_mapping`).
    """
    name: str
    video: str | list[str]
    kind: str                      # "MOVIE" | "SEQUENCE"
    offset: int                    # timeline frame − source frame
    first: int                     # first timeline frame shown
    last: int                      # last timeline frame shown (inclusive)
    n_frames: int                  # source frames available (Blender's count; the worker re-checks)
    fps: float = 0.0
    texture: dict = field(default_factory=dict)

    def video_frame(self, t: int) -> int:
        return int(t) - self.offset

    def frames(self, start: int | None = None, end: int | None = None, step: int = 1
               ) -> tuple[list[int], list[int]]:
        """(timeline frames, source frames) for [start, end] every `step`, checked against the
        strip's shown range. Default: the whole shown range."""
        start = self.first if start is None else int(start)
        end = self.last if end is None else int(end)
        step = int(step)
        if step < 1:
            raise AddonError(f"frame step must be 1 or more, got {step}")
        if end < start:
            raise AddonError(f"{self.name}: frame range {start}-{end} is empty")
        if start < self.first or end > self.last:
            raise AddonError(f"{self.name}: frames {start}-{end} are outside the frames the strip "
                             f"shows ({self.first}-{self.last})")
        timeline = list(range(start, end + 1, step))
        source = [self.video_frame(t) for t in timeline]
        if source[0] < 1 or source[-1] > self.n_frames:
            raise AddonError(f"{self.name}: frames {start}-{end} show source frames "
                             f"{source[0]}-{source[-1]}, outside the clip (1-{self.n_frames})")
        return timeline, source


def _abspath(path: str, id_data) -> str:
    library = getattr(id_data, "library", None)
    return os.path.normpath(bpy.path.abspath(path, library=library))


def _first_number(name: str) -> int | None:
    digits = re.findall(r"(\d+)", os.path.splitext(os.path.basename(name))[0])
    return int(digits[-1]) if digits else None


def from_strip(strip, scene=None) -> Source:
    """The Source of a movie or image strip, or AddonError naming what is wrong with it."""
    if strip is None:
        raise AddonError("no active strip: select a movie or image strip in the Sequencer")
    kind = strip.type
    name = strip.name
    if kind not in {"MOVIE", "IMAGE"}:
        raise AddonError(f"strip {name!r} is a {kind.lower()} strip; choose a movie or image strip")
    if len(getattr(strip, "retiming_keys", ()) or ()) > 0:
        raise AddonError(f"strip {name!r} is retimed; remove its retiming to reconstruct it frame by frame")
    if getattr(strip, "use_reverse_frames", False):
        raise AddonError(f"strip {name!r} plays reversed; turn off Reverse Frames first")
    if (getattr(strip, "strobe", 1.0) or 1.0) > 1.0:
        raise AddonError(f"strip {name!r} uses strobe; set Strobe to 1 first")
    anim = int(round(getattr(strip, "animation_offset_start", 0) or 0))
    frame_start = int(round(strip.frame_start))
    first, last = int(strip.frame_final_start), int(strip.frame_final_end) - 1
    duration = int(strip.frame_duration)
    offset = frame_start - 1 - anim
    if kind == "MOVIE":
        path = _abspath(strip.filepath, strip.id_data)
        if not os.path.isfile(path):
            raise AddonError(f"strip {name!r}: movie file not found: {path}")
        if duration <= 0:
            raise AddonError(f"strip {name!r}: {path} has zero frames (or Blender cannot read it)")
        fps = float(getattr(strip, "fps", 0.0) or 0.0)
        # Image user: frame (t − start + 1) + offset, clamped to `duration` before the offset.
        texture = {"path": path, "source": "MOVIE", "frame_start": frame_start,
                   "frame_offset": anim, "frame_duration": duration}
        return Source(name, path, "MOVIE", offset, first, last, anim + duration, fps, texture)
    directory = _abspath(strip.directory, strip.id_data)
    files = [os.path.join(directory, e.filename) for e in strip.elements]
    if not files:
        raise AddonError(f"strip {name!r}: image sequence has zero frames")
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise AddonError(f"strip {name!r}: image file not found: {missing[0]}"
                         + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    # An image-sequence texture picks files by the number in their name.
    number = _first_number(files[0])
    numbered = number is not None and all(
        _first_number(f) == number + i for i, f in enumerate(files))
    texture = {"path": files[0], "source": "SEQUENCE" if numbered and len(files) > 1 else "FILE",
               "frame_start": frame_start,
               "frame_offset": (number - 1 + anim) if numbered else 0,
               "frame_duration": duration}
    fps = float(scene.render.fps / scene.render.fps_base) if scene is not None else 0.0
    return Source(name, files, "SEQUENCE", offset, first, last, len(files), fps, texture)


def active_source(scene) -> Source:
    """The Source of the scene's active strip."""
    strip = compat.active_strip(scene)
    return from_strip(strip, scene)


def from_video_file(path: str, n_frames: int, fps: float = 0.0) -> Source:
    """A movie file placed as Blender places a strip at frame 1: timeline frame N = video frame N."""
    path = os.path.abspath(path)
    texture = {"path": path, "source": "MOVIE", "frame_start": 1, "frame_offset": 0,
               "frame_duration": int(n_frames)}
    return Source(os.path.basename(path), path, "MOVIE", 0, 1, int(n_frames), int(n_frames), fps, texture)
