"""The policy's linear layers by oneDNN against PyTorch's default (MKL) on this CPU, one thread.

For a config's policy (default ``cpu_learn.toml``: 48 px, 256-unit heads, minibatches of 512,
8 envs an actor), in ``--rounds`` rounds taking turns so that other load hits both alike:
- each linear layer alone: an actor's forward (rows: ``actors.envs_per_actor``, no gradient)
  and a learner's forward and backward (rows: ``learner.minibatch_size``), by each kernel;
- the whole PPO update (``learner.ppo.ppo_update`` on a random batch of
  ``learner.steps_per_update``) with ``learner.onednn_linear`` "on" and "off", its CPU seconds:
  two policies trained side by side, update for update, freed memory kept as the learner keeps
  it (``learner.malloc_keep_mib``);
- an actor's batched ``act``, the same way.
The figures are medians over the rounds; ``chosen`` says which kernel each product runs on
(``protocol.linear_kernels.usable``) when oneDNN is on, and ``auto_chooses_onednn`` whether the
default ("auto") turns it on for this CPU. Also a large square product's rate, by each.

    .venv/bin/python -m benchmarks.parts.linear_kernels [--config deploy/configs/cpu_learn.toml] [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.record import write_json
from protocol import linear_kernels
from protocol.config import SystemConfig
from protocol.config_loading import load_config

ROOT = Path(__file__).resolve().parents[2]


def cpu_us(call: Callable[[], object], min_s: float = 0.2) -> float:
    """CPU microseconds a call, over at least ``min_s`` of this thread's CPU (after one untimed call)."""
    call()
    done, start = 0, time.thread_time()
    while time.thread_time() - start < min_s:
        call()
        done += 1
    return (time.thread_time() - start) / done * 1e6


def layer_timings(rows: int, in_features: int, out_features: int, train: bool) -> dict[str, float]:
    x = torch.randn(rows, in_features, requires_grad=train)
    weight = torch.randn(out_features, in_features, requires_grad=train)
    bias = torch.randn(out_features, requires_grad=train)
    grad = torch.randn(rows, out_features)

    def run(kernel: Callable) -> Callable[[], object]:
        if not train:
            return lambda: kernel(x, weight, bias)

        def step() -> None:
            x.grad = weight.grad = bias.grad = None
            kernel(x, weight, bias).backward(grad)
        return step

    with torch.set_grad_enabled(train):
        chosen = "onednn" if linear_kernels.usable(x, weight) else "default"
        onednn = linear_kernels._OneDnnLinear.apply if train else linear_kernels.onednn
        return {"default_us": cpu_us(run(F.linear)), "onednn_us": cpu_us(run(onednn)), "chosen": chosen}


class Sides:
    """The policy twice, ``learner.onednn_linear`` true and false, each with its optimizer, trained on
    one random batch of ``learner.steps_per_update``: long-lived, as in a learner and an actor."""

    def __init__(self, config: SystemConfig) -> None:
        import dataclasses

        from benchmarks.parts.ppo_update import fake_chunks
        from learner.ppo import assemble_batch, make_optimizer
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes
        from testkit.chunks import random_obs

        shapes, n_actions = observation_shapes(config.env), action_dim(config.env)
        chunks = fake_chunks(shapes, n_actions, config.learner.steps_per_update, np.random.default_rng(0))
        self.batch = assemble_batch(chunks, [np.ones(c.steps, bool) for c in chunks], 0,
                                    config.learner.gamma, config.learner.gae_lambda)
        self.obs = random_obs(shapes, config.actors.envs_per_actor, np.random.default_rng(0))
        self.trained: dict[bool, tuple] = {}
        for use_onednn in (True, False):
            cfg = dataclasses.replace(config.learner, onednn_linear="on" if use_onednn else "off")
            torch.manual_seed(0)
            policy = build_policy(shapes, n_actions, cfg)
            self.trained[use_onednn] = (policy, make_optimizer(policy, cfg), cfg)
            self.update_cpu_s(use_onednn)  # the first update pays for kernel selection

    def update_cpu_s(self, use_onednn: bool) -> float:
        """CPU seconds of one PPO update."""
        from learner.ppo import ppo_update

        policy, optimizer, cfg = self.trained[use_onednn]
        start = time.process_time()
        ppo_update(policy, optimizer, self.batch, cfg, cfg.learning_rate, cfg.clip_range)
        return time.process_time() - start

    def act_us(self, use_onednn: bool) -> float:
        policy = self.trained[use_onednn][0]
        return cpu_us(lambda: policy.act(self.obs), 0.5)


def square_gmacs(side: int = 1024) -> dict[str, float]:
    """A large square product's rate by each kernel, 1e9 multiply-accumulates per CPU second."""
    a, b = torch.randn(side, side), torch.randn(side, side)
    return {"default": side ** 3 / cpu_us(lambda: a @ b) / 1e3,
            "onednn": side ** 3 / cpu_us(lambda: linear_kernels.onednn(a, b, None)) / 1e3}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "deploy" / "configs" / "cpu_learn.toml"))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides on top of --config")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args()

    from learner.memory import keep_freed_memory
    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    torch.set_num_threads(1)
    config = load_config(SystemConfig, args.config, args.set)
    keep_freed_memory(config.learner.malloc_keep_mib)
    if linear_kernels._onednn_linear is None:
        raise SystemExit("this PyTorch has no oneDNN linear (torch.ops.mkldnn._linear_pointwise): nothing to compare")
    policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner)
    shapes = [(m.in_features, m.out_features) for m in policy.modules() if isinstance(m, torch.nn.Linear)]
    actor_rows, learner_rows = config.actors.envs_per_actor, config.learner.minibatch_size
    sides = Sides(config)
    rounds: dict[str, list] = {}
    for r in range(args.rounds):
        for i, o in shapes:
            rounds.setdefault(f"actor {actor_rows}x{i}->{o}", []).append(layer_timings(actor_rows, i, o, train=False))
            rounds.setdefault(f"learner {learner_rows}x{i}->{o}", []).append(layer_timings(learner_rows, i, o, train=True))
        # The two sides in turn, in this process (the same malloc settings), each first in every other round.
        for side in ((True, False) if r % 2 == 0 else (False, True)):
            name = "onednn" if side else "default"
            rounds.setdefault(f"update_cpu_s_{name}", []).append(sides.update_cpu_s(side))
            rounds.setdefault(f"act_us_{name}", []).append(sides.act_us(side))
        for kernel, rate in square_gmacs().items():
            rounds.setdefault(f"square_gmacs_{kernel}", []).append(rate)
        print(f"round {r + 1}/{args.rounds}: update CPU s {rounds['update_cpu_s_onednn'][-1]:.2f} oneDNN, "
              f"{rounds['update_cpu_s_default'][-1]:.2f} default", flush=True)

    figures: dict = {"config": args.config, "overrides": args.set, "rounds": args.rounds, "torch_threads": 1,
                     "actor_rows": actor_rows, "learner_rows": learner_rows, "layers": {},
                     "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                     "auto_chooses_onednn": linear_kernels.wanted("auto")}
    print(f"\n{'product':>28} {'default us':>11} {'oneDNN us':>10} {'speedup':>8} {'chosen':>8}")
    for name, runs in rounds.items():
        if not name.startswith(("actor ", "learner ")):
            figures[name] = statistics.median(runs)
            continue
        default, onednn = (statistics.median(run[k] for run in runs) for k in ("default_us", "onednn_us"))
        figures["layers"][name] = {"default_us": default, "onednn_us": onednn, "speedup": default / onednn,
                                   "chosen": runs[0]["chosen"]}
        print(f"{name:>28} {default:11.0f} {onednn:10.0f} {default / onednn:7.2f}x {runs[0]['chosen']:>8}")
    chosen = [layer["speedup"] for name, layer in figures["layers"].items()
              if name.startswith("learner ") and layer["chosen"] == "onednn"]
    figures.update({"learner_layers_by_onednn": len(chosen), "learner_layer_speedup_min": min(chosen, default=1.0),
                    "learner_layer_speedup_max": max(chosen, default=1.0)})
    figures["update_speedup"] = figures["update_cpu_s_default"] / figures["update_cpu_s_onednn"]
    figures["act_speedup"] = figures["act_us_default"] / figures["act_us_onednn"]
    samples = config.learner.steps_per_update * config.learner.epochs
    print(f"\nPPO update ({samples} samples in minibatches of {learner_rows}): {figures['update_cpu_s_onednn']:.2f} "
          f"against {figures['update_cpu_s_default']:.2f} CPU s, {figures['update_speedup']:.2f}x; an actor's act "
          f"({actor_rows} obs): {figures['act_us_onednn']:.0f} against {figures['act_us_default']:.0f} us, "
          f"{figures['act_speedup']:.2f}x; a 1024^3 product: {figures['square_gmacs_onednn']:.0f} against "
          f"{figures['square_gmacs_default']:.0f} GMAC/s (medians of {args.rounds} rounds); "
          f"PyTorch's CPU capability {figures['cpu_capability']}, so 'auto' runs "
          f"{'oneDNN' if figures['auto_chooses_onednn'] else 'MKL'} here")
    if args.json:
        write_json(args.json, "linear_kernels", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
