"""Where the PPO update's CPU goes, ours beside SB3's, and how much faster ours could still get.

Both sides are ``benchmarks/parts/ppo_update.py``'s: the same network, batch and minibatches.
Each runs its whole update ``--repeats`` times, alternating with the other. One run of each
side's pair is timed plain (its CPU seconds); the other runs under ``torch.profiler``.
The profile puts every op's own CPU time in one of three parts:
- the convolutions, forward and backward;
- the linear products (``mm``, ``addmm``);
- the rest (activations, losses, the optimizer, copies).
The rest is the plain run's time less the products': the profiler's cost per op falls on the
many small ops, not on the few large products.

Beside them, the products' arithmetic rate: their floating-point operations, counted from the
network's layer shapes, over their time. It is set against what one large matrix product
reaches on this core (``torch.mm`` of 2048 x 2048 in float32, the same threads; the fastest,
measured once per pair of runs), which is about as fast as this core multiplies.

The ceiling is SB3's update time over our products' alone: the ratio ours would reach if all
of the rest were free and the products ran no faster.

    python -m benchmarks.parts.ppo_ceiling [--repeats 5] [--threads 1] [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from benchmarks.parts.ppo_update import (
    add_update_shape,
    fill_sb3_buffer,
    sb3_model,
    train_sb3,
    update_inputs,
)
from benchmarks.record import write_json
from learner.ppo import assemble_batch, make_optimizer, ppo_update
from protocol.policy import build_policy

CONVOLUTION_OPS = ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::_convolution",
                   "aten::thnn_conv2d", "aten::_slow_conv2d_forward", "aten::_slow_conv2d_backward")
LINEAR_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")
PARTS = ("convolutions", "linear", "rest")


def part_of(op: str) -> str:
    return "convolutions" if op in CONVOLUTION_OPS else "linear" if op in LINEAR_OPS else "rest"


def product_flops_per_sample(policy: nn.Module, obs: dict[str, torch.Tensor]) -> dict[str, float]:
    """Floating-point operations of one sample's forward and backward through the policy's
    convolutions and linear layers: 2 per multiply-add; the backward's weight gradient costs what
    the forward did, and so does its input gradient, which only layers after the first need."""
    flops = {"convolutions": 0.0, "linear": 0.0}
    hooks = []

    def count(module: nn.Module, inputs: tuple, output: torch.Tensor) -> None:
        if isinstance(module, nn.Conv2d):
            per_output = module.in_channels * module.kernel_size[0] * module.kernel_size[1] // module.groups
            part = "convolutions"
        else:
            per_output, part = module.in_features, "linear"
        multiply_adds = output[0].numel() * per_output  # output: a batch of one
        passes = 2 + int(inputs[0].requires_grad)  # forward, weight gradient, input gradient
        flops[part] += 2.0 * multiply_adds * passes

    for module in policy.modules():
        if isinstance(module, (nn.Conv2d, nn.Linear)):
            hooks.append(module.register_forward_hook(count))
    try:
        one = {key: value[:1] for key, value in obs.items()}
        policy.evaluate(*policy.model_inputs(one), torch.zeros(1, policy.log_std.numel()))
    finally:
        for hook in hooks:
            hook.remove()
    return flops


def profiled_parts(run: Callable[[], object]) -> dict[str, float]:
    """CPU seconds of ``run()``'s ops by part, from torch's profiler (each op's own time)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run()
    seconds = dict.fromkeys(PARTS, 0.0)
    for event in prof.key_averages():
        seconds[part_of(event.key)] += event.self_cpu_time_total / 1e6
    return seconds


def cpu_seconds(run: Callable[[], object]) -> float:
    start = time.process_time()
    run()
    return time.process_time() - start


def large_product_gflops(size: int = 2048, repeats: int = 5) -> float:
    """GFLOP/s of the fastest of ``repeats`` float32 ``torch.mm`` of two size x size matrices."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best = min(cpu_seconds(lambda: torch.mm(a, b)) for _ in range(repeats))
    return 2.0 * size ** 3 / best / 1e9


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_update_shape(parser)
    parser.add_argument("--repeats", type=int, default=5, help="alternating pairs of runs of each side")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (0: torch's default)")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as one flat JSON object")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    shapes, n_actions, cfg, chunks = update_inputs(args)
    torch.manual_seed(0)
    policy = build_policy(shapes, n_actions, cfg)
    optimizer = make_optimizer(policy, cfg)
    keep = [np.ones(len(chunk.actions), bool) for chunk in chunks]
    batch = assemble_batch(chunks, keep, 0, cfg.gamma, cfg.gae_lambda)
    model = sb3_model(shapes, n_actions, cfg, torch.device("cpu"))
    # Each side: (what comes before an update, untimed; the update). SB3's rollout buffer is
    # filled afresh each time, as its collection does; ours' batch is assembled once, as the learner's is.
    sides: dict[str, tuple[Callable[[], object], Callable[[], object]]] = {
        "ours": (lambda: None, lambda: ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)),
        "sb3": (lambda: fill_sb3_buffer(model, chunks), lambda: train_sb3(model)),
    }
    for before, run in sides.values():  # first calls pay for kernel selection
        before()
        run()

    plain: dict[str, list[float]] = {side: [] for side in sides}
    profiled: dict[str, dict[str, list[float]]] = {side: {part: [] for part in PARTS} for side in sides}
    peaks = []
    for _ in range(args.repeats):  # alternating, so load on the machine hits both sides alike
        peaks.append(large_product_gflops())
        for side, (before, run) in sides.items():
            before()
            plain[side].append(cpu_seconds(run))
            before()
            for part, seconds in profiled_parts(run).items():
                profiled[side][part].append(seconds)

    flops = product_flops_per_sample(policy, batch.obs)
    samples = args.steps * args.epochs
    peak = max(peaks)  # the core's rate is its best: a slow spell of the machine only lowers it
    figures: dict = {"image_size": args.image_size, "steps_per_update": args.steps, "minibatch": args.minibatch,
                     "epochs": args.epochs, "hidden": args.hidden, "repeats": args.repeats,
                     "torch_threads": torch.get_num_threads(),
                     "cpu_capability": torch.backends.cpu.get_cpu_capability(),
                     "large_product_gflops": round(peak, 1)}
    for side in sides:
        total = statistics.median(plain[side])
        parts = {part: statistics.median(profiled[side][part]) for part in PARTS}
        parts["rest"] = max(total - parts["convolutions"] - parts["linear"], 0.0)
        figures[f"{side}_update_cpu_s"] = round(total, 4)
        for part, seconds in parts.items():
            figures[f"{side}_{part}_cpu_s"] = round(seconds, 4)
            figures[f"{side}_{part}_share"] = round(seconds / total, 3)
        for part in ("convolutions", "linear"):
            rate = flops[part] * samples / parts[part] / 1e9
            figures[f"{side}_{part}_gflops"] = round(rate, 1)
            figures[f"{side}_{part}_of_large_product"] = round(rate / peak, 3)
    ours_products = figures["ours_convolutions_cpu_s"] + figures["ours_linear_cpu_s"]
    figures["ratio_ours_over_sb3_cpu_median"] = round(figures["sb3_update_cpu_s"] / figures["ours_update_cpu_s"], 3)
    figures["ceiling_ratio_rest_free"] = round(figures["sb3_update_cpu_s"] / ours_products, 3)
    figures["ratio_if_rest_halved"] = round(
        figures["sb3_update_cpu_s"] / (ours_products + figures["ours_rest_cpu_s"] / 2), 3)
    figures["plain_runs_cpu_s"] = plain

    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"PPO update's CPU by part, {args.steps} samples x {args.epochs} epochs, minibatch "
                        f"{args.minibatch}, {args.image_size} px ({torch.get_num_threads()} threads; medians of "
                        f"{args.repeats})")
    for column in ("side", "update s", "convolutions s", "GFLOP/s", "linear s", "GFLOP/s", "rest s"):
        table.add_column(column, justify="right")
    for side in sides:
        table.add_row(side, *(f"{figures[f'{side}_{key}']:.3f}" if key.endswith("_s") else f"{figures[f'{side}_{key}']:.0f}"
                              for key in ("update_cpu_s", "convolutions_cpu_s", "convolutions_gflops",
                                          "linear_cpu_s", "linear_gflops", "rest_cpu_s")))
    Console().print(table)
    print(f"one large float32 product on this core: {peak:.0f} GFLOP/s; ours/SB3 {figures['ratio_ours_over_sb3_cpu_median']:.2f}x; "
          f"with all of the rest free {figures['ceiling_ratio_rest_free']:.2f}x, with half of it "
          f"{figures['ratio_if_rest_halved']:.2f}x")
    if args.json:
        write_json(args.json, "ppo_ceiling", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
