#!/usr/bin/env bash
# Lint, type-check and test: what CI runs (through .ci/run) and what the README's test command runs.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/ruff check .
.venv/bin/mypy protocol
# Two workers, each given whole files (a file's module fixtures then run once): most tests wait
# on launched processes, so two at a time finish in about two thirds of the time on 2 cores.
# GCRL_TEST_WORKERS=0 runs them one after another in this process (e.g. for pdb). Tests marked
# "alone" run afterwards with nothing beside them.
run() { .venv/bin/python -m pytest -q "$@" || { code=$?; [ "$code" -eq 5 ] || return "$code"; }; }  # 5: none selected
run -n "${GCRL_TEST_WORKERS:-2}" --dist loadfile -m "not alone" "$@"
run -m alone "$@"
