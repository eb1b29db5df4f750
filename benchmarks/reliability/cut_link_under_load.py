"""How often the multi-host cut-link test passes on a loaded machine.

Runs ``tests/test_multihost_netns.py`` (four network namespaces, one actor's link cut for
10 s) ``--runs`` times, while a second process keeps running the launched-system tests
(``tests/test_system.py``) beside it, which is what two pytest workers do in
``tests/check.sh``. Each run's outcome, duration and (on failure) the line that says why go
to ``--json``. Needs root and iproute2, as the test does.

    sudo .venv/bin/python -m benchmarks.reliability.cut_link_under_load --runs 8 --json results/benchmarks/cut_link_under_load.json
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from benchmarks.record import ROOT, write_json


def pytest(args: list[str], basetemp: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *args,
                           "--basetemp", str(basetemp)], cwd=ROOT, env=env, capture_output=True, text=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--no-load", action="store_true", help="no launched-system tests beside it")
    parser.add_argument("--busy-loops", type=int, default=0,
                        help="this many processes spinning on a CPU beside it as well (or alone, with --no-load)")
    parser.add_argument("--json", default="")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="cut-link-"))
    stop, load_rounds = threading.Event(), []

    def load() -> None:
        while not stop.is_set():
            done = pytest(["tests/test_system.py"], work / "load")
            load_rounds.append(done.returncode)

    loader = None if args.no_load else threading.Thread(target=load, daemon=True)
    if loader is not None:
        loader.start()
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy_loops)]
    runs = []
    try:
        for i in range(args.runs):
            started = time.monotonic()
            done = pytest(["tests/test_multihost_netns.py"], work / f"run{i}")
            why = re.search(r"^E\s+Failed: (.*)$", done.stdout, re.M)
            runs.append({"passed": done.returncode == 0, "seconds": round(time.monotonic() - started, 1),
                         "why": why.group(1) if why else ("" if done.returncode == 0 else done.stdout[-300:]),
                         "load_average": list(os.getloadavg())})
            print(f"run {i + 1}/{args.runs}: {'passed' if runs[-1]['passed'] else 'FAILED'} "
                  f"in {runs[-1]['seconds']:.0f} s {runs[-1]['why']}", flush=True)
    finally:
        stop.set()
        for spinner in spinners:
            spinner.kill()
            spinner.wait()
        if loader is not None:
            loader.join()
    passed = sum(r["passed"] for r in runs)
    print(f"{passed} of {len(runs)} passed" + ("" if loader is None else
                                              f", beside {len(load_rounds)} rounds of tests/test_system.py")
          + (f" and {args.busy_loops} busy loops" if args.busy_loops else ""))
    if args.json:
        write_json(args.json, "cut_link_under_load", {
            "runs": runs, "passed": passed, "of": len(runs), "busy_loops": args.busy_loops,
            "load": None if loader is None else {
                "tests": "tests/test_system.py", "rounds": len(load_rounds),
                "rounds_failed": sum(code != 0 for code in load_rounds)}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
