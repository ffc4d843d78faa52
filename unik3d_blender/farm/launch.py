"""Run `python -m model ...` or `python -m unik3d_blender ...` from this extension folder where
the module cannot be found by name: inside Blender's own executable (its Python ignores
PYTHONPATH) and under a farm engine that starts programs without setting the environment
(Flamenco's `exec`):

    blender -b --factory-startup --python-exit-code 1 --python EXT/unik3d_blender/farm/launch.py -- unik3d_blender ARGS
    python EXT/unik3d_blender/farm/launch.py model frames ARGS

The extension folder this file sits in goes first on sys.path; what follows `--` (or the script's
name) is the module and its command line. The exit status is the command's own (2 for bad input,
one line on stderr): a script's SystemExit ends Blender with its code.
"""
import os
import runpy
import sys

MODULES = ("model", "unik3d_blender")


def main() -> None:
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    if not argv or argv[0] not in MODULES:
        sys.stderr.write(f"error: launch.py runs {' or '.join(MODULES)}, got {argv[:1]}\n")
        sys.exit(2)
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.dirname(os.path.dirname(here))
    # The script's own folder is not a package root: keep its modules from shadowing others.
    sys.path[:] = [root] + [p for p in sys.path if os.path.abspath(p or ".") not in (here, root)]
    sys.argv = argv
    runpy.run_module(argv[0], run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
