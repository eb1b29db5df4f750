"""The policy's images stacked into the channels-last layout: OpenCV's merge against PyTorch's copy.

``GoalConditionedPolicy.model_inputs`` stacks a batch's image channels (RGB and the goal mask)
into the layout of the CNN's weights once per batch: a learner's whole update batch, an actor's
envs. This times ``protocol.policy.stack_channels_last`` (OpenCV's ``merge`` on the CPU) against
what it replaced (``torch.cat`` then ``.contiguous(memory_format=torch.channels_last)``) at an
actor's, a minibatch's and an update's batch sizes, the two taking turns in each of ``--rounds``
rounds on one thread; the figures are the medians of their CPU per call.

    .venv/bin/python -m benchmarks.parts.image_stacking [--image-size 48] [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics

import torch

from benchmarks.parts.linear_kernels import cpu_us
from benchmarks.record import write_json
from protocol.policy import stack_channels_last

BATCHES = (8, 512, 4096)  # cpu_learn.toml: an actor's envs, a minibatch, an update's batch


def torch_copy(planes: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat(planes, dim=1).contiguous(memory_format=torch.channels_last)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=48)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args()
    torch.set_num_threads(1)
    side = args.image_size
    figures: dict = {"image_size": side, "channels": "rgb 3 + goal_mask 1", "rounds": args.rounds}
    print(f"{'batch':>6} {'PyTorch us':>11} {'OpenCV us':>10} {'speedup':>8}")
    for n in BATCHES:
        planes = [torch.randint(0, 256, (n, 3, side, side), dtype=torch.uint8),
                  torch.randint(0, 2, (n, 1, side, side), dtype=torch.uint8)]
        if not torch.equal(stack_channels_last(planes), torch_copy(planes)):
            raise SystemExit("stack_channels_last does not give PyTorch's tensor: nothing to compare")
        runs: dict[str, list[float]] = {"torch_us": [], "opencv_us": []}
        for r in range(args.rounds):  # in turns, each first every other round
            sides = [("torch_us", torch_copy), ("opencv_us", stack_channels_last)]
            for name, stack in sides if r % 2 == 0 else sides[::-1]:
                runs[name].append(cpu_us(lambda stack=stack, planes=planes: stack(planes)))
        row = {name: statistics.median(times) for name, times in runs.items()}
        row["speedup"] = row["torch_us"] / row["opencv_us"]
        figures.update({f"{name}_{n}": value for name, value in row.items()})
        print(f"{n:>6} {row['torch_us']:11.0f} {row['opencv_us']:10.0f} {row['speedup']:7.2f}x")
    if args.json:
        write_json(args.json, "image_stacking", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
