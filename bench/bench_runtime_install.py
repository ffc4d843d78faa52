"""Time and disk size of a managed CPU runtime install (what an artist waits for after pressing
Install Runtime), per phase. Installs into a temporary folder (or --runtime-dir) through the same
job the preferences and `--install-runtime` run, from whatever pip's configuration points at.
Usage: python bench/bench_runtime_install.py [--torch cpu] [--cold] [--keep DIR]
(--cold: without pip's cache, as a first install on a new machine)."""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--torch", default="cpu", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--cold", action="store_true", help="no pip cache (PIP_NO_CACHE_DIR=1)")
    parser.add_argument("--keep", default=None, metavar="DIR", help="install here and keep it")
    args = parser.parse_args()
    from unik3d_blender.worker.runtime import environment
    from unik3d_blender.worker.runtime.install import InstallJob
    if args.cold:
        os.environ["PIP_NO_CACHE_DIR"] = "1"
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="unik3d_bench_runtime_"))
    phases: dict[str, float] = {}
    last = [None, time.perf_counter()]

    def track(job: InstallJob) -> None:
        if job.phase != last[0]:
            now = time.perf_counter()
            if last[0] is not None:
                phases[last[0]] = phases.get(last[0], 0.0) + now - last[1]
            last[0], last[1] = job.phase, now

    try:
        job = InstallJob(folder, torch=args.torch, online=True)
        t0 = time.perf_counter()
        job.start()
        state = job.wait(track, interval=0.1)
        total = time.perf_counter() - t0
        if last[0] is not None:
            phases[last[0]] = phases.get(last[0], 0.0) + time.perf_counter() - last[1]
        if state != "done":
            print(f"install {state}: {job.error}")
            return 1
        env = environment.env_dir(folder)
        size = environment.disk_size(env)
        site = next(env.glob("lib/python*/site-packages"), None) or env / "Lib" / "site-packages"
        torch_size = environment.disk_size(site / "torch") if (site / "torch").exists() else 0
        print(f"torch build {job.build.requirement} ({job.build.label}); pip cache "
              f"{'off' if args.cold else 'on'}")
        for phase in ("venv", "resolving", "downloading", "installing", "verifying"):
            if phase in phases:
                print(f"  {phase:12s} {phases[phase]:6.1f} s")
        print(f"total {total:.1f} s; on disk {size / 1e9:.2f} GB (torch {torch_size / 1e9:.2f} GB) in {env}")
        print(f"worker hello: torch {job.hello.get('torch')}, devices {job.hello.get('devices')}")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
