"""A shot on one machine against the same shot as a farm job (the OpenJD bundle run by openjd-cli).

    python bench/bench_farm.py                     # 60 frames, level 0, 2 Infer tasks of 30
    python bench/bench_farm.py --frames 120 --size 320x180 --level 3 --chunk 40 --parallel 3

Times, on this machine, for the same clip, weights (the bundled model) and settings:
  - one process: `python -m unik3d_blender CLIP --frames 1-N -o single.blend` (worker + build);
  - the bundle: its Infer chunks as `openjd run --step Infer -tp Chunk=...` processes, `--parallel`
    of them at once on one predictions folder (as a farm's nodes would), then `openjd run --step
    Build`; the same in one `openjd run --step Build --run-dependencies` session (tasks one after
    another, as on a single node);
  - the engine's overhead per task: `openjd run` of a one-frame chunk against the bare
    `python -m model frames` of that frame, and the bare command's own start-up (interpreter,
    torch, weights) that every task pays once.
Runs alternate (single, farm, single, farm ...) and the medians of `--repeat` rounds are printed,
so the machine's load (2 shared cores here) falls on both alike. With N cores shared by the
parallel tasks, they only win once each task has cores of its own: the figure says what 2
processes on this machine's cores give, not what 2 GPU nodes give.
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _openjd() -> str:
    found = shutil.which("openjd", path=str(Path(sys.executable).parent)) or shutil.which("openjd")
    if not found:
        sys.exit("bench_farm: openjd-cli is not installed (pip install -r scripts/requirements-dev.txt)")
    return found


def _run(cmd: list[str], **kw) -> float:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if cmd[0].endswith("openjd"):
        env.pop("PYTHONPATH")   # the job sets it to the bundle's copy
    t0 = time.perf_counter()
    res = subprocess.run(cmd, cwd=kw.get("cwd", ROOT), env=env, capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"bench_farm: {' '.join(cmd[:6])} ... failed:\n{(res.stdout + res.stderr)[-3000:]}")
    return time.perf_counter() - t0


def _parallel(cmds: list[list[str]], cwd: Path) -> float:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    t0 = time.perf_counter()
    procs = [subprocess.Popen(c, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for c in cmds]
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            sys.exit(f"bench_farm: a parallel Infer task failed:\n{out[-3000:]}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--level", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=30)
    ap.add_argument("--parallel", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    from synth.tracked_shot import make_clip
    openjd = _openjd()
    w, h = (int(v) for v in args.size.split("x"))
    n = args.frames
    level = ["--resolution-level", str(args.level)]
    with tempfile.TemporaryDirectory(prefix="bench_farm_") as tmp_name:
        tmp = Path(tmp_name)
        clip = make_clip(tmp / "plate.mkv", n=n, w=w, h=h)
        bundle = tmp / "job"
        _run([sys.executable, "-m", "unik3d_blender", "--farm-bundle", str(bundle), str(clip), "--frames", f"1-{n}",
              "--chunk-size", str(args.chunk), *level, "--python", sys.executable, "--cache", str(tmp / "cache"),
              "-o", str(tmp / "out" / "farm.blend")])
        template = str(bundle / "template.yaml")
        values = ["-p", f"file://{bundle / 'openjd_parameters.yaml'}"]
        chunks = [f"{a}-{min(a + args.chunk - 1, n)}" for a in range(1, n + 1, args.chunk)]
        rows: dict[str, list[float]] = {k: [] for k in ("single", "farm_parallel", "farm_infer", "farm_build",
                                                         "farm_one_session", "engine_task", "bare_task")}
        for r in range(args.repeat):
            for d in ("out", "cache", "single"):
                shutil.rmtree(tmp / d, ignore_errors=True)
            rows["single"].append(_run([sys.executable, "-m", "unik3d_blender", str(clip), "--frames", f"1-{n}",
                                        *level, "--cache", str(tmp / "single"), "-o", str(tmp / "single.blend")]))
            infer = _parallel([[openjd, "run", template, *values, "--step", "Infer", "-tp", f"Chunk={c}"]
                               for c in chunks[:args.parallel]], tmp)
            for c in chunks[args.parallel:]:   # more chunks than parallel slots: the rest after
                infer += _parallel([[openjd, "run", template, *values, "--step", "Infer", "-tp", f"Chunk={c}"]], tmp)
            build = _run([openjd, "run", template, *values, "--step", "Build"], cwd=tmp)
            rows["farm_infer"].append(infer)
            rows["farm_build"].append(build)
            rows["farm_parallel"].append(infer + build)
            for d in ("out", "cache"):
                shutil.rmtree(tmp / d, ignore_errors=True)
            rows["farm_one_session"].append(_run([openjd, "run", template, *values, "--step", "Build",
                                                  "--run-dependencies"], cwd=tmp))
            shutil.rmtree(tmp / "cache", ignore_errors=True)
            rows["engine_task"].append(_run([openjd, "run", template, *values, "--step", "Infer", "-tp",
                                             "Chunk=1-1"], cwd=tmp))
            shutil.rmtree(tmp / "cache", ignore_errors=True)
            rows["bare_task"].append(_run([sys.executable, "-m", "model", "frames", str(clip), "--frames", "1-1",
                                           "--out", str(tmp / "cache"), *level, "-q"]))
            print(f"round {r + 1}/{args.repeat} done", file=sys.stderr)
    med = {k: statistics.median(v) for k, v in rows.items()}
    load = os.getloadavg()
    print(f"bench_farm: {n} frames {w}x{h}, level {args.level}, bundled model, {os.cpu_count()} CPUs "
          f"(load average {load[0]:.1f} / {load[1]:.1f} over 1 / 5 min at the end; "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}); medians of {args.repeat} alternating rounds")
    print(f"  one process (python -m unik3d_blender):          {med['single']:7.1f} s")
    print(f"  bundle, {args.parallel} Infer tasks at once + Build:        {med['farm_parallel']:7.1f} s "
          f"(Infer {med['farm_infer']:.1f} s, Build {med['farm_build']:.1f} s; {len(chunks)} chunks of {args.chunk})")
    print(f"  bundle in one openjd session (tasks in turn):    {med['farm_one_session']:7.1f} s")
    print(f"  per task: openjd run of a 1-frame chunk {med['engine_task']:.2f} s, the bare command "
          f"{med['bare_task']:.2f} s → engine overhead {med['engine_task'] - med['bare_task']:.2f} s a task "
          f"(the bare command's start-up and model load are paid by every task as well)")


if __name__ == "__main__":
    main()
