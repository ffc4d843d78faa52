"""Frame lists as farm engines cut them: OpenJD's balanced chunks (`1-44`), single frames (`3-3`),
stepped chunks (`1-33:2`), Flamenco's merged chunks (`9,10,20-24`), Blender's `A..B`. The worker
side (model/frame_spec.py) and the add-on (unik3d_blender/farm/frames.py) parse them alike."""
from __future__ import annotations

import pytest

from model import frame_spec
from model.errors import UniK3DError
from unik3d_blender.errors import AddonError
from unik3d_blender.farm import frames as addon_frames

PARSERS = [pytest.param((frame_spec.parse, UniK3DError), id="model"),
           pytest.param((addon_frames.parse, AddonError), id="addon")]

GOOD = [
    ("7", [7]),
    ("3-3", [3]),
    ("1-5", [1, 2, 3, 4, 5]),
    (" 2 - 4 ", [2, 3, 4]),
    ("1-9:4", [1, 5, 9]),
    ("1-10:4", [1, 5, 9]),
    ("1..3", [1, 2, 3]),
    ("9,10,20-22", [9, 10, 20, 21, 22]),
    ("1-3,5,7-11:2", [1, 2, 3, 5, 7, 9, 11]),
    ("20-22,1-2", [1, 2, 20, 21, 22]),       # sorted numerically, whatever the order given
    ("1-5,3-7", [1, 2, 3, 4, 5, 6, 7]),       # a frame given twice counts once
]
BAD = ["", " ", "x", "1-", "-3", "0", "0-4", "5-2", "1-4:0", "1-4:-1", "1,,2", "1-2-3", "1.5", "a-b"]


@pytest.mark.parametrize("parse_error", PARSERS)
@pytest.mark.parametrize("text,want", GOOD)
def test_both_parsers_read_every_engine_chunk(parse_error, text, want):
    parse, _ = parse_error
    assert parse(text) == want


@pytest.mark.parametrize("parse_error", PARSERS)
@pytest.mark.parametrize("text", BAD)
def test_both_parsers_refuse_malformed_lists_in_one_line_naming_the_option(parse_error, text):
    parse, error = parse_error
    with pytest.raises(error) as exc:
        parse(text, "--frames")
    assert str(exc.value).startswith("--frames") and "\n" not in str(exc.value)


def test_openjd_chunks_of_a_range_cover_it_exactly():
    """OpenJD's balanced chunks of 1-130 (44 a task) and its stepped chunks join back into the range."""
    chunks = ["1-44", "45-87", "88-130"]
    got = sorted(f for c in chunks for f in frame_spec.parse(c))
    assert got == list(range(1, 131))
    stepped = ["1-33:2", "35-65:2", "67-97:2", "99-129:2"]
    assert sorted(f for c in stepped for f in addon_frames.parse(c)) == list(range(1, 130, 2))


@pytest.mark.parametrize("text,step,want", [
    ("1-10", None, (list(range(1, 11)), 1)),
    ("1-10", 3, ([1, 4, 7, 10], 3)),                 # --frames 1-10 --step 3, as before
    ("1-129:2", None, (list(range(1, 130, 2)), 2)),
    ("1-44,45-87,88-130", None, (list(range(1, 131)), 1)),
    ("5", None, ([5], 1)),
])
def test_a_shot_is_one_run_of_frames(text, step, want):
    assert addon_frames.shot_frames(text, step) == want


@pytest.mark.parametrize("text,step,needle", [
    ("1-3,7-9", None, "frames 4-6 are missing"),
    ("1-9:2,10", None, "frames 2,4,6,8 are missing"),
    ("1-10:2", 3, "frame 4 is missing"),
    ("1-3", 0, "frame step must be a whole number of frames ≥ 1, got 0"),
])
def test_a_shot_with_a_gap_names_the_frames_left_out(text, step, needle):
    with pytest.raises(AddonError, match=needle):
        addon_frames.shot_frames(text, step)


def test_a_long_gap_is_named_in_a_short_line():
    with pytest.raises(AddonError) as exc:
        addon_frames.shot_frames(",".join(str(n) for n in range(1, 200, 2)) + ",200")
    text = str(exc.value)
    assert "(99 frames)" in text and len(text) < 200


def test_format_frames_names_runs():
    assert addon_frames.format_frames([1, 2, 3, 5, 7, 8, 9]) == "1-3,5,7-9"
    assert addon_frames.format_shot([1, 3, 5], 2) == "1-5:2"
    assert addon_frames.parse(addon_frames.format_shot(list(range(4, 20, 5)), 5)) == [4, 9, 14, 19]


def test_range_step_chunks_of_a_job_without_task_chunking():
    """Chunk starts 1-COUNT:SIZE over the frames' positions: every frame once, in order."""
    frames = frame_spec.parse("10-139")
    starts = frame_spec.parse(f"1-{len(frames)}:44")
    got = [f for s in starts for f in frame_spec.chunk(frames, s, 44, len(frames))]
    assert starts == [1, 45, 89] and got == frames
    with pytest.raises(UniK3DError, match="cut for 131"):
        frame_spec.chunk(frames, 1, 44, 131)      # the job's frames were edited, its starts not
    with pytest.raises(UniK3DError, match="--chunk-start 200"):
        frame_spec.chunk(frames, 200, 44, len(frames))
