#!/usr/bin/env bash
# One-time set-up on a fresh machine: a virtual environment in .venv with focusgs-warp (editable)
# and its test tools. Idempotent: re-running only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# These torch/torchvision releases lie on disk on the project's CPU machines (pip takes them from
# there); elsewhere pip downloads them. pyproject.toml itself only asks for ranges.
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
.venv/bin/python -m pip install -q -e ".[dev]"
