"""CPU threading defaults for the long-lived processes (the worker, `python -m model`)."""
from __future__ import annotations

import os


def passive_openmp_waits() -> None:
    """Let OpenMP threads sleep, not spin, when they wait at the end of a parallel region.

    Must run before torch is imported (libgomp reads it once, when it loads); a value the user
    set is kept. On the 2-core test machine this cut the CPU time of a ViT-S predict by about a
    quarter while other processes shared the cores (spinning threads burn the core the other
    thread is waiting for), and was no slower when the cores were free (bench/bench_model.py)."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
