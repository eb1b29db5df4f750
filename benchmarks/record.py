"""What every benchmark's ``--json`` file says besides its figures: when, at which commit,
on which machine and under what load, so a published figure can be checked against it.

    {"benchmark": NAME, "provenance": {date, commit, dirty, command, machine, load_average},
     "figures": {...}}

Files meant for publication go under ``results/benchmarks/``.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


# The instruction sets that move this project's figures: the renderer's and torch's kernels
# (bfloat16 runs several times slower than float32 without the last four).
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_tile")


def cpu_description() -> dict[str, Any]:
    """The CPU's model name and which of ``SIMD_FLAGS`` it has (Linux; empty elsewhere): this
    project's machines change between sessions, and the same code then measures differently."""
    from protocol.devices import cpu_info

    model, flags = cpu_info()
    return {"model": model, "simd": [f for f in SIMD_FLAGS if f in flags]}


def command_line(argv: list[str] | None = None, module: str | None = None) -> str:
    """How this benchmark was started, as typed at the repository root: ``python -m
    benchmarks.<kind>.<name> ARGS``. ``module`` and ``argv`` default to this process's."""
    args = sys.argv[1:] if argv is None else argv
    if module is None:
        spec = getattr(sys.modules.get("__main__"), "__spec__", None)
        module = spec.name if spec is not None else None
    # Quoted as a shell needs them: a --variant of two settings is one argument with a space.
    return shlex.join(["python", *(["-m", module] if module else sys.argv[:1]), *args])


def provenance() -> dict[str, Any]:
    cpu = cpu_description()
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": _git("rev-parse", "HEAD") or "unknown",
        # Changed code, not the results a run writes as it goes (the soak's report, say).
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results")),
        "command": command_line(),
        "machine": {"host": platform.node(), "cpu": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "python": platform.python_version(),
                    "cpu_model": cpu.get("model", ""), "cpu_simd": cpu.get("simd", [])},
        "load_average": list(os.getloadavg()),
    }


def write_json(path: str | os.PathLike, benchmark: str, figures: dict[str, Any]) -> None:
    """Write ``figures`` with their provenance; the load average is read at the end of the run."""
    record = {"benchmark": benchmark, "provenance": provenance(), "figures": figures}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(record, indent=1, sort_keys=False) + "\n")
    print(f"wrote {len(figures)} figures to {path}")


def read_figures(path: str | os.PathLike) -> dict[str, Any]:
    """The figures of a file ``write_json`` wrote."""
    return dict(json.loads(Path(path).read_text())["figures"])
