"""benchmarks/parts/gpu_check.py, the script for the first minutes on a CUDA machine, runs here in its tiny mode."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_gpu_script_runs_in_tiny_mode_and_writes_its_four_files(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "benchmarks.parts.gpu_check", "--tiny", "--out", str(tmp_path)], cwd=ROOT,
                          env={**os.environ, "MUJOCO_GL": "egl"}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    detectors = json.loads((tmp_path / "gpu_detectors.json").read_text())
    assert detectors["provenance"]["commit"]
    for name in ("grounding_dino_swin_t", "owlvit_b32"):
        rows = detectors["figures"]["models"][name]["rows"]
        assert [r["batch"] for r in rows] == detectors["figures"]["batches"]
        assert all(r["images_per_s"] > 0 for r in rows)
    ppo = json.loads((tmp_path / "gpu_ppo_update.json").read_text())["figures"]
    assert ppo["runs"]["cpu"]["seconds"] > 0
    actor = json.loads((tmp_path / "gpu_actor_forward.json").read_text())["figures"]
    assert {r["observations"] for r in actor["rows"]} == {1, 4}
    inference = json.loads((tmp_path / "gpu_inference_service.json").read_text())["figures"]
    assert [r["actors"] for r in inference["rows"]] == [1, 4]
    assert all(r["observations_per_s"] > 0 and r["round_trip_p95_ms"] >= r["round_trip_p50_ms"] > 0
               for r in inference["rows"])


def test_without_a_gpu_the_full_run_says_where_to_run_it() -> None:
    import torch

    if torch.cuda.is_available():
        return
    done = subprocess.run([sys.executable, "-m", "benchmarks.parts.gpu_check", "--out", "/nonexistent"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--tiny" in done.stderr
