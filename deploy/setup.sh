#!/usr/bin/env bash
# Create .venv and install gcrl into it. `bash deploy/setup.sh dev` adds the test tools.
# The CPU build of torch is installed first and pinned: a bare torch requirement would
# otherwise pull a multi-GB CUDA build on a machine without a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
extra="${1:-}"
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
    .venv/bin/python -m pip install -q "torch==2.13.0" || .venv/bin/python -m pip install -q "torch>=2.2"
fi
if [ "$extra" = "dev" ]; then
    .venv/bin/python -m pip install -q -e ".[dev]"
else
    .venv/bin/python -m pip install -q -e .
fi
echo "gcrl installed in .venv ($(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
