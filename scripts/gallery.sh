#!/usr/bin/env bash
# Regenerate the README's gallery (docs/gallery/*) from the shipped samples with the bundled demo
# model. Needs the .venv that scripts/setup.sh makes; extra options go to scripts/gallery.py.
set -euo pipefail
cd "$(dirname "$0")/.."
exec .venv/bin/python scripts/gallery.py "$@"
