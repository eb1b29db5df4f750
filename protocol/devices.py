"""Which torch device a role computes on: one rule for the learner and the detector backends."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

# CPU features that make bfloat16 matrix products fast; without them torch emulates them.
BFLOAT16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def pick_device(name: str, key: str) -> Any:
    """``name`` ('auto', 'cpu', 'cuda', 'cuda:N') -> a ``torch.device``.

    'auto' is CUDA when a device is visible, else the CPU, said in one log line (on the
    logger of the role ``key`` belongs to: ``learner.device`` logs as ``gcrl.learner``).
    Asking for CUDA where none is visible is an error naming ``key``, the setting to change.
    """
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        logging.getLogger(f"gcrl.{key.split('.')[0]}").info(
            "%s = 'auto': no CUDA device visible (torch %s), running on the CPU", key, torch.__version__)
        return torch.device("cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"{key} = {name!r} but no CUDA device is visible; use 'auto' or 'cpu'")
    return torch.device(name)


def cpu_info(cpuinfo: Path = Path("/proc/cpuinfo")) -> tuple[str, set[str]]:
    """The CPU's model name and feature flags (Linux's ``/proc/cpuinfo``; empty where it cannot be read)."""
    try:
        lines = cpuinfo.read_text().splitlines()
    except OSError:
        return "", set()
    model = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "")
    flags = next((set(line.split(":", 1)[1].split()) for line in lines if line.startswith("flags")), set())
    return model, flags


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str]:
    """The CPU's feature flags (empty where ``/proc/cpuinfo`` cannot be read)."""
    return cpu_info(cpuinfo)[1]


def slow_bfloat16(device_type: str, precision: str, flags: set[str]) -> str | None:
    """Why ``precision`` will be slow on this device, or None: bfloat16 on a CPU whose ``flags``
    (known, not empty) name no bfloat16 instructions runs several times slower than float32
    (results/benchmarks/ppo_update_avx2.json: 0.11x SB3's float32 on an AVX2-only CPU)."""
    if precision != "bfloat16" or device_type != "cpu" or not flags or flags & set(BFLOAT16_CPU_FLAGS):
        return None
    return ("learner.precision = 'bfloat16' on a CPU without bfloat16 instructions (no "
            f"{' or '.join(BFLOAT16_CPU_FLAGS)}): its update runs about 8x slower than in float32 "
            "(results/benchmarks/ppo_update_avx2.json); set learner.precision = 'float32' here")
