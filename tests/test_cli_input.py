"""The command line goes where its input says, wherever the input stands among the options."""
from __future__ import annotations

import pytest

pytest.importorskip("bpy")

from unik3d_blender.cli import is_video_call  # noqa: E402


@pytest.mark.parametrize("argv,video", [
    (["clip.mp4", "-o", "shot.blend"], True),
    (["-o", "shot.blend", "clip.mp4"], True),                       # the option first
    (["--weights", "w.safetensors", "-o", "a.blend", "clip.MOV"], True),
    (["-o", "a.blend", "--lens-samples", "3", "clip.mkv"], True),     # a video option's value
    (["-o", "a.blend", "photo.jpg"], False),
    (["--turntable", "orbit.mp4", "-o", "a.blend", "photo.jpg"], False),   # an output, not the input
    (["--camera", "cam.json", "-o", "a.blend", "photo.jpg"], False),
    (["--prediction", "p.npz", "photo.jpg", "-o", "a.blend"], False),
    (["--output=a.blend", "clip.webm"], True),
    (["photo.jpg", "--frames", "1-3", "-o", "a.blend"], True),        # --frames always means video
    (["--combine", "clip_unik3d", "-o", "shot.blend"], True),
])
def test_video_is_told_by_the_input_not_the_order(argv, video):
    assert is_video_call(argv) is video
