"""Where ``deploy/setup.sh`` gets the CPU build of torch from: pip's own configuration, or
PyTorch's CPU wheel index.

On a stock Linux machine pip's index offers torch's CUDA build (a wheel that depends on
``nvidia-*`` packages, several GB in all); PyTorch's CPU wheel index offers ``2.13.0+cpu``.
A machine whose pip is configured otherwise (a local wheel directory, a mirror of the CPU
index) may already get the CPU build. So the choice is made from what pip itself would
install: ``pip install --dry-run --report`` of the torch requirement (metadata only, no
wheel is downloaded), then the chosen wheel is read:

- version ``X+cpu``, or no ``nvidia-*`` / ``triton`` requirement (a CPU build, e.g. macOS
  or a CPU-only platform): ``default``, install with pip's configuration as it is;
- version ``X+cuNNN`` / ``X+rocm...`` or a requirement on ``nvidia-*`` / ``triton``:
  ``cpu-index``, install from ``CPU_INDEX`` (``--index-url``);
- pip finds no such torch (offline, no wheel for this Python): ``none``.

Standard library only: setup.sh runs it with the fresh venv's python before anything is
installed::

    python deploy/torch_choice.py "torch==2.13.0" "torch>=2.2"
    -> cpu-index torch==2.13.0 https://download.pytorch.org/whl/cpu

(stdout: the choice, the requirement it holds for, and the CPU index.)

``--report FILE`` reads a recorded report instead of running pip (the tests).
The reason goes to stderr, in words.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from typing import Any

# PyTorch's own CPU wheel index; GCRL_TORCH_CPU_INDEX names another (a mirror of it).
CPU_INDEX = os.environ.get("GCRL_TORCH_CPU_INDEX") or "https://download.pytorch.org/whl/cpu"
GPU_REQUIREMENTS = re.compile(r"^\s*(nvidia[-_]|triton\b|pytorch[-_]triton)", re.IGNORECASE)


def torch_item(report: dict[str, Any]) -> dict[str, Any] | None:
    """The report's entry for torch (the wheel pip chose), or None."""
    for item in report.get("install", []):
        if str(item.get("metadata", {}).get("name", "")).lower() == "torch":
            return item
    return None


def gpu_requirements(item: dict[str, Any]) -> list[str]:
    """The wheel's requirements that only a GPU build has (``nvidia-*``, ``triton``)."""
    requires = item.get("metadata", {}).get("requires_dist") or []
    return [r for r in requires if GPU_REQUIREMENTS.match(r)]


def is_cpu_build(item: dict[str, Any]) -> bool:
    version = str(item.get("metadata", {}).get("version", ""))
    local = version.partition("+")[2].lower()
    if local.startswith("cpu"):
        return True
    if local.startswith(("cu", "rocm", "xpu")):
        return False
    return not gpu_requirements(item)


def decide(report: dict[str, Any]) -> tuple[str, str]:
    """('default' | 'cpu-index' | 'none', the reason in words) for one dry-run report."""
    item = torch_item(report)
    if item is None:
        return "none", "pip's dry run chose no torch wheel"
    version = item.get("metadata", {}).get("version", "?")
    url = str(item.get("download_info", {}).get("url", ""))
    wheel = url.rsplit("/", 1)[-1] or "?"
    if is_cpu_build(item):
        return "default", f"pip's configuration gives a CPU build of torch ({version}, {wheel})"
    needs = gpu_requirements(item)
    why = f"it requires {', '.join(r.split(';')[0].strip() for r in needs[:3])}" + (", ..." if len(needs) > 3 else "") \
        if needs else f"its version is {version}"
    return "cpu-index", (f"pip's configuration gives a CUDA build of torch ({version}, {wheel}; {why}; "
                         f"several GB), so the CPU build comes from {CPU_INDEX}")


def dry_run(requirement: str, python: str = sys.executable, timeout_s: float = 300.0) -> dict[str, Any] | None:
    """pip's report of what ``pip install requirement`` would install (torch alone), or None."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "report.json")
        command = [python, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-deps",
                   "--only-binary", ":all:", "--quiet", "--report", path, requirement]
        try:
            done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
        except (OSError, subprocess.TimeoutExpired) as exc:
            print(f"torch_choice: pip's dry run did not finish: {exc}", file=sys.stderr)
            return None
        if done.returncode != 0 or not os.path.isfile(path):
            last = [line for line in done.stderr.splitlines() if line.strip() and "is ignored" not in line]
            print(f"torch_choice: pip's dry run of {requirement!r} failed: {' | '.join(last[-2:])}", file=sys.stderr)
            return None
        with open(path) as f:
            return json.load(f)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("requirements", nargs="+", help="torch requirements to try in order, e.g. 'torch==2.13.0'")
    parser.add_argument("--python", default=sys.executable, help="the interpreter whose pip decides")
    parser.add_argument("--report", default=None, help="read this recorded dry-run report instead of running pip")
    args = parser.parse_args(argv)
    for requirement in args.requirements:
        if args.report:
            with open(args.report) as f:
                report: dict[str, Any] | None = json.load(f)
        else:
            report = dry_run(requirement, args.python)
        choice, reason = ("none", "no report") if report is None else decide(report)
        if choice != "none":
            print(f"torch: {reason}", file=sys.stderr)
            print(choice, requirement, CPU_INDEX)
            return 0
    # Nothing resolved through pip's configuration (offline or no wheel for this Python):
    # the CPU index is the one left to try.
    print("torch: pip's configuration resolved no torch; trying PyTorch's CPU wheel index", file=sys.stderr)
    print("none", args.requirements[0], CPU_INDEX)
    return 0


if __name__ == "__main__":
    sys.exit(main())
