"""The prepared GPU check (bench/bench_cuda.py) keeps working between the sessions that have a GPU:
its dry run on the CPU compares the CPU with itself (every deviation within the parity tolerances)
and writes its figures, and without CUDA it says so in one line and exits 2."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "bench_cuda.py"


def test_dry_run_on_the_cpu_reports_every_figure(tmp_path):
    out = tmp_path / "cuda.json"
    res = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--archs", "vits", "--levels", "0",
                          "--repeats", "1", "--size", "160x120", "--json", str(out)],
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert res.stdout.count("within the parity tolerances") == 1  # the exact row
    got = json.loads(out.read_text())
    assert got["device"] == "CPU" and got["size"] == [160, 120]
    row = got["archs"]["vits"]
    assert set(row["parity"]) == set(row["timing"]) == {"exact level 0", "fast level 0"}
    assert row["parity"]["exact level 0"]["rays_max_rad"] < 5e-4
    assert row["parity"]["exact level 0"]["distance_max_rel"] < 1e-3
    assert all(t["median_s"] > 0 and len(t["times_s"]) == 1 for t in row["timing"].values())


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_without_cuda_it_says_so_in_one_line():
    res = subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, timeout=300)
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(lines) == 1 and "no CUDA device here" in lines[0]
