"""The command lines behind `python -m unik3d_blender`: one photo (`image.py`), a video or the
chunks of a shot (`video.py`) and the runtime install (`runtime.py`), all ending the same way
(`exits.py`)."""
from __future__ import annotations

import sys
from typing import Sequence


def is_video_call(argv: Sequence[str]) -> bool:
    """Whether these arguments ask for the video command (a movie input wherever it stands,
    --frames or --combine); both parsers are light, neither loads Blender."""
    from . import image, video
    return video.wants_video(list(argv), image.build_parser())


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--install-runtime" in argv:
        from . import runtime  # the installer needs neither bpy nor the reconstruction code
        return runtime.main(argv)
    if is_video_call(argv):
        from . import video
        return video.main(argv)
    from . import image
    return image.main(argv)
