"""How many bad inputs keep the command lines' promise (README, *Exit status*): every case of
`tests/promise_cases.py` — unwritable outputs, an output that is an input, late refusals,
leftovers, Ctrl-C at each stage, out-of-bounds values, messages — run against the image command
(`python -m unik3d_blender PHOTO`, also `--from-prediction`), the video command, `--combine` and
`python -m model`, each in a folder of its own with its own temp folder and process group.

    python bench/bench_promise.py [--pattern P] [--cli C] [--name TEXT] [--work DIR] [--show]

Prints each case as kept or BROKEN (with what broke), then the counts per pattern and command
line. Needs torch and the bpy module; fixture weights stand in for a checkpoint.
"""
from __future__ import annotations

import argparse
import collections
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    from tests.promise_cases import CLIS, PATTERNS, cases, make_fixtures, run_all
    parser = argparse.ArgumentParser()
    parser.add_argument("--pattern", choices=PATTERNS)
    parser.add_argument("--cli", choices=CLIS)
    parser.add_argument("--name", default="", help="only cases whose name contains this")
    parser.add_argument("--work", default=None, help="keep the case folders here (default: a temp folder)")
    parser.add_argument("--show", action="store_true", help="also print each case's last stderr line")
    args = parser.parse_args()
    chosen = [c for c in cases() if (args.pattern in (None, c.pattern)) and (args.cli in (None, c.cli))
              and args.name in c.name]
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_promise_"))
    t0 = time.perf_counter()
    try:
        from tests.fixture_weights import write_fixture
        weights = work / "fixture_vits.safetensors"
        if not weights.exists():
            write_fixture("vits", weights)
        fx = make_fixtures(work / "fixtures", weights)
        results = run_all(work / "cases", fx, chosen, say=lambda line: print(line, flush=True),
                          show=args.show)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    kept = sum(r.kept for r in results)
    print(f"\n{kept} of {len(results)} bad inputs kept the promise ({time.perf_counter() - t0:.0f} s)")
    for key, label in (("pattern", "pattern"), ("cli", "command line")):
        table = collections.defaultdict(lambda: [0, 0])
        for r in results:
            row = table[getattr(r.case, key)]
            row[0] += r.kept
            row[1] += 1
        print(f"by {label}: " + ", ".join(f"{k} {a}/{b}" for k, (a, b) in table.items()))
    return 0 if kept == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
