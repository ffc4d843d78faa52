"""Which photos a caller means: files, folders and glob patterns → a list of files, and the
names their collections get. No bpy, so the command line works it out before Blender loads.
"""
from __future__ import annotations

import glob
import os
import re
from typing import Any, Iterable

from ..errors import AddonError

# What the worker decodes (8/16-bit images). Float EXR/HDR files are not offered: they can be
# reconstructed as an image datablock (Blender decodes them), not as files (validate.py).
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".tga")

_GLOB_MAGIC = re.compile(r"[*?[]")


def natural_key(path: str) -> list:
    """Sort key that puts IMG_2 before IMG_10, as file browsers do."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path)]


def is_photo_name(path: str) -> bool:
    return os.path.splitext(path)[1].lower() in IMAGE_EXTENSIONS


def has_pattern(text: str) -> bool:
    """Whether `text` has glob characters (* ? [)."""
    return bool(_GLOB_MAGIC.search(text))


def name_stem(name: str) -> str:
    """The name a reconstruction of a photo named `name` (a file's or a datablock's) is given:
    without its ending."""
    stem, ext = os.path.splitext(name)
    return (stem if ext and stem else name) or "UniK3D"


def photo_stem(path: str | os.PathLike) -> str:
    """The name a reconstruction of the photo file `path` is given."""
    return name_stem(os.path.basename(os.fspath(path)))


def expand(items: Iterable[Any], repeats: list[str] | None = None) -> list[Any]:
    """Files, in order: a folder gives its photos (the extensions above, not its subfolders), a
    glob pattern that names no file itself gives the files it matches, anything else is taken as
    one photo (checked later). Both in natural order; a file named twice is taken once. Items
    that are not paths (image datablocks) pass through as they are; `repeats`, when given, gets
    the paths taken once though named again. AddonError for a folder without photos or a pattern
    that matches nothing."""
    out: list[Any] = []
    seen: set[str] = set()

    def add(path: str) -> None:
        key = os.path.normcase(os.path.abspath(path))
        if key not in seen:
            seen.add(key)
            out.append(path)
        elif repeats is not None:
            repeats.append(path)

    for item in items:
        if not isinstance(item, (str, os.PathLike)):
            out.append(item)
            continue
        text = os.path.expanduser(os.fspath(item))
        if os.path.isdir(text):
            found = sorted((os.path.join(text, name) for name in os.listdir(text)
                            if is_photo_name(name) and os.path.isfile(os.path.join(text, name))), key=natural_key)
            if not found:
                raise AddonError(f"{os.path.abspath(text)}: no photos in this folder "
                                 f"({', '.join(IMAGE_EXTENSIONS)})")
            for path in found:
                add(path)
        elif not os.path.exists(text) and has_pattern(text):
            found = sorted((p for p in glob.glob(text) if os.path.isfile(p)), key=natural_key)
            if not found:
                raise AddonError(f"{text}: no file matches this pattern")
            for path in found:
                add(path)
        else:
            add(text)
    return out


def unique_names(stems: Iterable[str]) -> list[str]:
    """The names Blender gives new datablocks with these names in a file that has none yet: the
    first as it is, later ones with the same name numbered .001, .002, ..."""
    taken: set[str] = set()
    out = []
    for stem in stems:
        name, n = stem, 0
        while name in taken:
            n += 1
            name = f"{stem}.{n:03d}"
        taken.add(name)
        out.append(name)
    return out
