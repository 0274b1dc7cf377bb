#!/usr/bin/env bash
# The dependency floors of pyproject.toml, checked: the committed tree (HEAD) in a fresh virtual
# environment with every direct dependency at the oldest release its floor allows (uv's
# `lowest-direct` resolution; the indirect ones as uv picks them), then the README's test command.
# A floor passes when that suite does.
#
#   scripts/check_floors.sh [WORK_DIR] [TORCH_REQUIREMENT]
#
# WORK_DIR (default: a new temporary folder) receives the tree and the environment. PyTorch is
# installed as TORCH_REQUIREMENT (default `torch==2.13.0+cpu`, the CPU build the README installs,
# found through pip's find-links where PIP_FIND_LINKS names them) rather than at its floor, whose
# default build on PyPI is a multi-GB CUDA one; pass `torch==2.3.0` (the floor) to check the floor itself.
# Needs python3 (3.11+), git and the package index (PyPI).
set -euo pipefail

root=$(cd "$(dirname "$0")/.." && pwd)
work=${1:-$(mktemp -d)}
torch_req=${2:-torch==2.13.0+cpu}
mkdir -p "$work/tree"
git -C "$root" archive HEAD | tar -x -C "$work/tree"
python3 -m venv "$work/venv"
"$work/venv/bin/pip" install -q uv
links=()
for dir in ${PIP_FIND_LINKS:-}; do links+=(--find-links "$dir"); done
"$work/venv/bin/uv" pip install --python "$work/venv/bin/python" --resolution lowest-direct "${links[@]}" \
    -e "$work/tree[test,ray]" "$torch_req"
"$work/venv/bin/uv" pip list --python "$work/venv/bin/python"
cd "$work/tree"
. "$work/venv/bin/activate"
ruff check cranebench tests benchmarks scripts && MUJOCO_GL=egl python -m pytest -q
