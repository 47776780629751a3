#!/usr/bin/env bash
# mypy over the installed layout. The checkout keeps services/ schemas/ sim/ ... at the top level
# and setuptools maps them to rfidnav.* through an import hook that mypy cannot follow, so this
# builds the same tree from symlinks (under .venv/, never committed) and checks package rfidnav.
set -euo pipefail
cd "$(dirname "$0")/.."
python=${PYTHON:-.venv/bin/python}
tree=.venv/typecheck
rm -rf "$tree"
mkdir -p "$tree/rfidnav"
for file in rfidnav/*.py; do ln -s "$PWD/$file" "$tree/rfidnav/"; done
for folder in services schemas sim benchmarks deploy; do ln -s "$PWD/$folder" "$tree/rfidnav/$folder"; done
MYPYPATH="$tree" exec "$python" -m mypy -p rfidnav "$@"
