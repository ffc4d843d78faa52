"""`python -m unik3d_blender --install-runtime [--runtime-dir DIR] [--torch auto|cpu|cuda]`.

The farm-node path to the same managed runtime the preferences install: the command line itself
is the consent to go online. Progress on stderr, one `error: ...` line and exit code 2 on failure
(the log file named), 130 when interrupted (Ctrl-C cancels the install and removes what it built).
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

from ..errors import AddonError
from ..worker.runtime import environment, torch_build
from . import exits
from .common import Parser


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="python -m unik3d_blender --install-runtime",
                description="Install the UniK3D inference runtime (a Python environment with torch).")
    p.add_argument("--install-runtime", action="store_true", required=True, help=argparse.SUPPRESS)
    p.add_argument("--runtime-dir", default=None, metavar="DIR",
                   help="where the runtime goes (default: the add-on's user folder)")
    p.add_argument("--torch", default="auto", choices=torch_build.CHOICES,
                   help="torch build: auto (CUDA matching the NVIDIA driver, else CPU), cpu or cuda")
    p.add_argument("-q", "--quiet", action="store_true", help="only the result on stderr")
    return p


def main(argv: Sequence[str]) -> int:
    args = build_parser().parse_args(list(argv))
    return exits.run(lambda: _install(args))


def _install(args) -> int:
    from ..worker.runtime.install import InstallJob
    t0 = time.perf_counter()
    last: list[str] = [""]

    def show(job: InstallJob) -> None:
        line = job.status_line()
        if not args.quiet and line != last[0]:
            last[0] = line
            sys.stderr.write(f"unik3d [{time.perf_counter() - t0:6.1f}s] {line}\n")
            sys.stderr.flush()

    job = InstallJob(args.runtime_dir, torch=args.torch, online=True)
    job.start()
    if not args.quiet:
        sys.stderr.write(f"unik3d: installing the runtime into {job.runtime_dir} "
                         f"(torch: {job.build.requirement}, {job.build.label}"
                         + (f"; {job.build.note}" if job.build.note else "") + f"), log {job.log_path}\n")
    try:
        state = job.wait(show, interval=0.5)
    except KeyboardInterrupt:
        job.cancel()
        job.wait(interval=0.1)
        raise exits.Interrupted(job.error or "interrupted") from None
    if state != "done":
        raise AddonError(job.error)
    found = environment.status(job.runtime_dir)
    sys.stderr.write(f"unik3d: runtime ready in {job.runtime_dir} ({found.message}) after "
                     f"{job.seconds:.0f} s\n")
    return exits.OK
