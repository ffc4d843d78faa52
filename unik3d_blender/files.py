"""Writing an output file so that a failure, at any point, leaves what was there before as it was:
the file is written under a temporary name beside it and renamed over the old one only when
complete (a rename within a folder is atomic), and the temporary is removed whatever happened."""
from __future__ import annotations

import os
from typing import Callable

from .errors import AddonError


def write_replacing(path: str, write: Callable[[str], object], what: str, suffix: str = "") -> str:
    """`write(tmp)` to a temporary name beside `path` (ending in `suffix`, for writers that pick
    the format from it), then renamed to `path`. An OSError is one AddonError line naming `path`
    and `what` ("the passes", "the camera JSON"). Returns `path`."""
    tmp = f"{path}.part{os.getpid()}{suffix}"
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise AddonError(f"{path}: cannot write {what} ({exc.strerror or exc})") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path
