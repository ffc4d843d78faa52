#!/usr/bin/env bash
# Set up both environments (Blender 5.0 module with torch, and Blender 4.2 LTS for the LTS checks),
# lint the whole tree with ruff, then run the whole test suite. This is the README's test command
# and what CI runs (which also lists the 15 slowest tests). The last line is pytest's summary.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
bash scripts/setup42.sh
.venv/bin/ruff check --quiet .
echo "ruff: no findings"
ARGS=(-q -rs)
if [ -n "${CI:-}" ]; then ARGS+=(--durations=15); fi
exec .venv/bin/python -m pytest "${ARGS[@]}" "$@"
