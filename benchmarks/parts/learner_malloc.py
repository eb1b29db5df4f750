"""What ``learner.malloc_keep_mib`` buys a CPU update: the same PPO update with glibc's
defaults and with freed memory kept, each in a child process of its own (malloc's settings
are per process), taking turns for ``--rounds`` rounds so that other load hits both alike.

Each child trains ``cpu_learn.toml``'s learner (48 px, 256-unit heads, ``--cnn-channels``,
minibatches of 512 over 4096 samples, 4 epochs, one torch thread) on a random batch: one
update to warm up, then ``--updates`` timed ones, and reports its CPU seconds and minor page
faults per minibatch and its resident memory. The figures are the medians over the rounds.

    .venv/bin/python -m benchmarks.parts.learner_malloc [--rounds 5] [--json results/benchmarks/learner_malloc.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.record import write_json
from protocol.config import LearnerConfig, SystemConfig

ROOT = Path(__file__).resolve().parents[2]
KEEP_MIB = LearnerConfig().malloc_keep_mib  # the learner's default


def child(keep_mib: int, updates: int, cnn_channels: int) -> dict[str, float]:
    """One side, in this process: -> CPU ms and minor faults per minibatch, resident MB."""
    import numpy as np
    import torch

    from benchmarks.parts.ppo_update import fake_chunks
    from learner.memory import keep_freed_memory
    from learner.ppo import assemble_batch, make_optimizer, ppo_update
    from protocol.config_loading import load_config
    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    keep_freed_memory(keep_mib)
    torch.set_num_threads(1)
    config = load_config(SystemConfig, ROOT / "deploy" / "configs" / "cpu_learn.toml",
                         [f"learner.cnn_channels={cnn_channels}"])
    cfg = config.learner
    shapes, n_actions = observation_shapes(config.env), action_dim(config.env)
    chunks = fake_chunks(shapes, n_actions, cfg.steps_per_update, np.random.default_rng(0))
    batch = assemble_batch(chunks, [np.ones(c.steps, bool) for c in chunks], 0, cfg.gamma, cfg.gae_lambda)
    torch.manual_seed(0)
    policy = build_policy(shapes, n_actions, cfg)
    optimizer = make_optimizer(policy, cfg)
    ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)  # warm-up
    faults, cpu = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.process_time()
    for _ in range(updates):
        ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)
    minibatches = updates * cfg.epochs * (len(batch) // cfg.minibatch_size)
    return {
        "cpu_ms_per_minibatch": (time.process_time() - cpu) / minibatches * 1e3,
        "minor_faults_per_minibatch": (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / minibatches,
        "resident_mb": int(Path("/proc/self/statm").read_text().split()[1]) * resource.getpagesize() / 2**20,
    }


def run_side(keep_mib: int, updates: int, cnn_channels: int) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks.parts.learner_malloc", "--child", str(keep_mib),
         "--updates", str(updates), "--cnn-channels", str(cnn_channels)],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=2, help="timed updates per child")
    parser.add_argument("--cnn-channels", type=int, default=32)
    parser.add_argument("--json", default=None)
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.updates, args.cnn_channels)))
        return 0
    sides = {"glibc_defaults": 0, "kept": KEEP_MIB}
    rounds: dict[str, list[dict[str, float]]] = {name: [] for name in sides}
    for round_index in range(args.rounds):
        for name, keep_mib in sides.items():
            rounds[name].append(run_side(keep_mib, args.updates, args.cnn_channels))
            print(f"round {round_index + 1}: {name}: {rounds[name][-1]}", flush=True)
    medians = {name: {key: statistics.median(r[key] for r in runs) for key in runs[0]} for name, runs in rounds.items()}
    ratio = medians["glibc_defaults"]["cpu_ms_per_minibatch"] / medians["kept"]["cpu_ms_per_minibatch"]
    print(f"CPU per minibatch: {medians['glibc_defaults']['cpu_ms_per_minibatch']:.1f} ms with glibc's defaults, "
          f"{medians['kept']['cpu_ms_per_minibatch']:.1f} ms with {KEEP_MIB} MiB kept: {ratio:.2f}x "
          f"(minor faults per minibatch {medians['glibc_defaults']['minor_faults_per_minibatch']:.0f} against "
          f"{medians['kept']['minor_faults_per_minibatch']:.0f}; resident {medians['glibc_defaults']['resident_mb']:.0f} "
          f"against {medians['kept']['resident_mb']:.0f} MB; medians of {args.rounds} rounds)")
    if args.json:
        write_json(args.json, "learner_malloc", {
            "keep_mib": KEEP_MIB, "cnn_channels": args.cnn_channels, "updates_per_child": args.updates,
            "rounds": args.rounds, "medians": medians, "per_round": rounds, "speedup": ratio,
        })
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
