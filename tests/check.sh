#!/usr/bin/env bash
# Lint, type-check and test: what CI runs (through .ci/run) and what the README's test command runs.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/mypy protocol
.venv/bin/python -m pytest -q "$@"
