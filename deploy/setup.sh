#!/usr/bin/env bash
# Create .venv and install gcrl into it.
#   bash deploy/setup.sh        the CPU build of torch, then gcrl
#   bash deploy/setup.sh dev    the same plus the test tools
#   bash deploy/setup.sh gpu    a CUDA build of torch and the detector extra (transformers),
#                               for a GPU box with an NVIDIA driver
# The CPU build of torch is installed first and pinned: a bare torch requirement would
# otherwise pull a multi-GB CUDA build on a machine without a GPU. Where pip's own
# configuration would give that CUDA build, the CPU build comes from PyTorch's CPU wheel
# index (deploy/torch_choice.py decides; GCRL_TORCH_CPU_INDEX names a mirror of it; if
# that index cannot be reached, setup stops rather than pull the CUDA build, unless
# GCRL_ALLOW_CUDA_TORCH=1).
# Afterwards deploy/gl_check.py makes a MuJoCo EGL context and names the system packages
# (apt-get line) if it cannot.
set -euo pipefail
cd "$(dirname "$0")/.."
extra="${1:-}"
case "$extra" in
    ""|dev|gpu) ;;
    *) echo "deploy/setup.sh: unknown choice '$extra'; use no argument (CPU), 'dev' (CPU + test tools) or 'gpu'" >&2
       exit 2 ;;
esac
if [ "$extra" = "gpu" ] && ! command -v nvidia-smi >/dev/null 2>&1 && [ "${GCRL_FORCE_GPU_SETUP:-0}" != "1" ]; then
    echo "deploy/setup.sh gpu: no NVIDIA driver here (nvidia-smi is not on PATH), so a CUDA build of torch" >&2
    echo "  (several GB) could not use a GPU. On this machine run 'bash deploy/setup.sh' for the CPU build;" >&2
    echo "  on a GPU box install the NVIDIA driver first, or set GCRL_FORCE_GPU_SETUP=1 to install anyway." >&2
    exit 3
fi
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "$extra" = "gpu" ]; then
    # The registry's Linux wheels of torch are CUDA builds; replace a CPU build left by an earlier setup.
    if .venv/bin/python -c "import torch, sys; sys.exit(0 if torch.version.cuda else 1)" 2>/dev/null; then
        echo "a CUDA build of torch is already installed"
    else
        .venv/bin/python -m pip uninstall -q -y torch 2>/dev/null || true
        .venv/bin/python -m pip install -q --no-cache-dir "torch>=2.2" || {
            echo "deploy/setup.sh gpu: no CUDA build of torch could be installed (see pip's message above)." >&2
            exit 3
        }
    fi
    .venv/bin/python -m pip install -q -e ".[detector]"
    .venv/bin/python -c "import torch; print('CUDA available:', torch.cuda.is_available(), '| devices:', torch.cuda.device_count())"
elif ! .venv/bin/python -c "import torch" 2>/dev/null; then
    # What pip would install decides (deploy/torch_choice.py reads its dry-run report): a
    # configuration that gives the CPU build (a local wheel directory, a mirror) is used as
    # it is; one that gives the CUDA build (a stock machine's) gets PyTorch's CPU wheel index.
    read -r choice requirement cpu_index < <(.venv/bin/python deploy/torch_choice.py "torch==2.13.0" "torch>=2.2")
    if [ "$choice" = "default" ]; then
        .venv/bin/python -m pip install -q "$requirement"
    elif .venv/bin/python -m pip install -q --index-url "$cpu_index" "$requirement"; then
        echo "torch: installed $requirement from $cpu_index"
    elif [ "${GCRL_ALLOW_CUDA_TORCH:-0}" = "1" ]; then
        echo "deploy/setup.sh: PyTorch's CPU wheel index ($cpu_index) could not be used; GCRL_ALLOW_CUDA_TORCH=1:" >&2
        echo "  installing the CUDA build from pip's own index (several GB)." >&2
        .venv/bin/python -m pip install -q "$requirement" || .venv/bin/python -m pip install -q "torch>=2.2"
    elif [ "$choice" = "none" ]; then
        echo "deploy/setup.sh: no torch could be found: neither pip's configuration nor PyTorch's CPU wheel" >&2
        echo "  index ($cpu_index) offers one (see pip's messages above; offline, or no wheel for this Python?)." >&2
        exit 3
    else
        # Not silently several GB: the user picks.
        echo "deploy/setup.sh: PyTorch's CPU wheel index ($cpu_index) could not be used (see pip's message" >&2
        echo "  above), and pip's own index offers only the CUDA build of torch here (several GB). Either" >&2
        echo "  set GCRL_TORCH_CPU_INDEX to a reachable mirror of that index, or set GCRL_ALLOW_CUDA_TORCH=1" >&2
        echo "  to install the CUDA build anyway; then run deploy/setup.sh again." >&2
        exit 3
    fi
fi
if [ "$extra" = "dev" ]; then
    .venv/bin/python -m pip install -q -e ".[dev]"
elif [ -z "$extra" ]; then
    .venv/bin/python -m pip install -q -e .
fi
echo "gcrl installed in .venv ($(.venv/bin/python -c 'import torch; print("torch", torch.__version__)'))"
# The env renders through EGL; its system libraries do not come from pip (deploy/gl_check.py:
# libegl1 libegl-mesa0 libgl1 libopengl0 libgl1-mesa-dri on Debian/Ubuntu). Said, not fatal:
# the Python side is installed either way.
.venv/bin/python -m deploy.gl_check || echo "deploy/setup.sh: gcrl is installed, but its env cannot render until the libraries above are installed" >&2
