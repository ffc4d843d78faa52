"""The command lines' promise kept, one case per pattern and command line (the cases marked
`quick` in tests/promise_cases.py; bench/bench_promise.py runs all of them): an output folder
that cannot be written (`/proc`, `/sys`), an output that is an input (also through links), late
refusals leaving the old files byte-identical, nothing left in the output folder or the temp
folder, Ctrl-C through a real SIGINT to the real process group at each stage, bounds on values
that would make a degenerate scene, and messages that name what is wrong."""
from __future__ import annotations

import pytest

pytest.importorskip("bpy")
pytest.importorskip("torch")
pytest.importorskip("av")

from tests.promise_cases import cases, make_fixtures, run_case  # noqa: E402

QUICK = [c for c in cases() if c.quick]


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory, fixture_checkpoint):
    return make_fixtures(tmp_path_factory.mktemp("promise_fixtures"), fixture_checkpoint("vits"))


def test_every_pattern_is_tried_in_every_command_line_it_applies_to():
    tried = {(c.pattern, c.cli) for c in QUICK}
    for pattern, clis in {"output path": ("image", "prediction", "video", "combine", "model"),
                          "input = output": ("prediction", "video", "combine", "model"),
                          "late refusal": ("image", "prediction", "video", "combine"),
                          "leftovers": ("prediction", "video", "combine"),
                          "ctrl-c": ("image", "prediction", "video", "combine", "model"),
                          "bounds": ("image", "prediction", "video", "combine", "model"),
                          "message": ("prediction", "video", "combine")}.items():
        for cli in clis:
            assert (pattern, cli) in tried, (pattern, cli)


@pytest.mark.parametrize("case", QUICK, ids=[f"{c.cli}: {c.name}" for c in QUICK])
def test_the_promise_is_kept(case, fixtures, tmp_path):
    result = run_case(case, tmp_path / "case", fixtures)
    assert result.kept, f"{'; '.join(result.broken)}\nstderr:\n{result.stderr[-3000:]}"
