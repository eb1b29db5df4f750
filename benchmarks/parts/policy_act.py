"""An actor's forward pass: ``GoalConditionedPolicy.act`` beside the same step through
``torch.distributions.Normal`` (what ``act`` did before: ``distribution`` + ``sample`` +
``log_prob``), side by side in one run.

For each setting (image size, head width, batch = the actor's ``envs_per_actor``) the two
take turns every ``--calls`` calls, for ``--rounds`` turns each, on one torch thread as an
actor runs; the figure is the median over the turns of the two's CPU per call. Both give the
same actions' log-probabilities and values (checked here before timing).

    .venv/bin/python -m benchmarks.parts.policy_act [--rounds 30] [--json results/benchmarks/policy_act.json]
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import numpy as np
import torch

from benchmarks.record import write_json
from protocol.config import EnvConfig, LearnerConfig
from protocol.policy import GoalConditionedPolicy, build_policy
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import random_obs

# (image size, head width): the launched default (deploy/configs/smoke.toml) and the paper's.
SETTINGS = ((64, 256), (224, 512))
BATCHES = (1, 2, 4)


@torch.inference_mode()
def act_through_normal(policy: GoalConditionedPolicy, obs: dict[str, np.ndarray]):
    """The reference: the acting step built on ``torch.distributions.Normal``."""
    tensors = {k: torch.as_tensor(np.asarray(obs[k])) for k in policy.obs_shapes}
    dist, value = policy.distribution(tensors)
    action = dist.sample()
    return action.numpy(), dist.log_prob(action).sum(-1).numpy(), value.numpy()


def cpu_per_call(act, calls: int) -> float:
    start = time.process_time()
    for _ in range(calls):
        act()
    return (time.process_time() - start) / calls


def check_same_step(policy: GoalConditionedPolicy, obs: dict[str, np.ndarray]) -> None:
    """``act``'s log-probabilities are the Normal's of its own actions; the values agree."""
    actions, log_probs, values = policy.act(obs)
    with torch.inference_mode():
        dist, reference_values = policy.distribution({k: torch.as_tensor(v) for k, v in obs.items()})
        reference = dist.log_prob(torch.as_tensor(actions)).sum(-1).numpy()
    np.testing.assert_allclose(log_probs, reference, rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(values, reference_values.numpy())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=30, help="turns of each side per setting")
    parser.add_argument("--calls", type=int, default=20, help="calls in one turn")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as actors/process.py runs it
    rng = np.random.default_rng(0)
    figures: dict = {"torch_threads": 1, "rounds": args.rounds, "calls_per_turn": args.calls}
    print(f"{'image':>6} {'hidden':>6} {'batch':>5} {'act us':>8} {'Normal us':>9} {'ratio':>6}")
    for image_size, hidden in SETTINGS:
        env = EnvConfig(image_size=image_size, goal_mode="mask")
        shapes = observation_shapes(env)
        torch.manual_seed(0)
        policy = build_policy(shapes, action_dim(env), LearnerConfig(hidden=hidden))
        for batch in BATCHES:
            obs = random_obs(shapes, batch, rng)
            check_same_step(policy, obs)
            sides = {"act": functools.partial(policy.act, obs),
                     "normal": functools.partial(act_through_normal, policy, obs)}
            for act in sides.values():  # warm: the first calls pick kernels
                cpu_per_call(act, 5)
            turns: dict[str, list[float]] = {name: [] for name in sides}
            for _ in range(args.rounds):
                for name, act in sides.items():
                    turns[name].append(cpu_per_call(act, args.calls))
            key = f"{image_size}px_{batch}"
            figures[f"hidden_{image_size}px"] = hidden
            figures[f"act_us_{key}"] = statistics.median(turns["act"]) * 1e6
            figures[f"normal_us_{key}"] = statistics.median(turns["normal"]) * 1e6
            figures[f"ratio_act_over_normal_{key}"] = statistics.median(
                a / b for a, b in zip(turns["act"], turns["normal"]))
            print(f"{image_size:>6} {hidden:>6} {batch:>5} {figures[f'act_us_{key}']:>8.0f} "
                  f"{figures[f'normal_us_{key}']:>9.0f} {figures[f'ratio_act_over_normal_{key}']:>5.2f}x")
    if args.json:
        write_json(args.json, "policy_act", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
