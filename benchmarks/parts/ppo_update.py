"""Our PPO update beside stable-baselines3's, on the same network, batch and minibatches.

Both sides train the paper's network (CNN 32@8x8/4, 64@4x4/2, 64@3x3/1 over RGB + goal
mask stacked, a 16-unit layer over proprioception, policy and value heads of two
``--hidden`` units) on the same random batch of ``--steps`` samples for ``--epochs``
epochs of ``--minibatch`` samples. Ours: ``learner.ppo.ppo_update`` on a batch assembled
from TrajectoryChunks with the learner's optimizer (fused Adam), once in float32 and once
with ``learner.precision = "bfloat16"``; SB3: ``PPO.train`` on a filled ``DictRolloutBuffer``
(float32, its own Adam). Ours runs its large linear products by oneDNN where the CPU has AVX-512
(``learner.onednn_linear = "auto"``, ``protocol/linear_kernels.py``; the JSON's ``onednn_linear_auto``
says which); a fourth side runs it with ``nn.Linear``'s own kernels, as SB3's are. The runs alternate (ours, ours bf16, ours with nn.Linear, SB3, ours, ...) so load on
the machine hits every side alike; the table
shows the fastest of ``--repeats`` runs each (the one least disturbed by other load on a
shared machine); medians go in the JSON too.

``--malloc-keep-mib N`` applies the learner's ``learner.malloc_keep_mib`` to this process,
so to both sides alike (malloc's settings are per process): the ratio with glibc kept from
paging memory in afresh every minibatch, as the learner runs, and SB3 given the same.

    .venv/bin/python -m benchmarks.parts.ppo_update [--image-size 84] [--malloc-keep-mib 512] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from benchmarks.record import write_json
from learner.ppo import assemble_batch, make_optimizer, ppo_update
from protocol.config import EnvConfig, LearnerConfig
from protocol.linear_kernels import wanted
from protocol.messages import TrajectoryChunk
from protocol.policy import IMAGE_KEYS, build_policy
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import make_chunk, random_obs

CHUNK_STEPS = 128


def fake_chunks(shapes: dict, n_actions: int, steps: int, rng: np.random.Generator) -> list[TrajectoryChunk]:
    """``steps`` random samples as chunks of CHUNK_STEPS from four actors, as the learner takes them in."""
    chunks = []
    for index in range(steps // CHUNK_STEPS):
        obs = random_obs(shapes, CHUNK_STEPS, rng)
        chunks.append(make_chunk(
            CHUNK_STEPS, n_actions, run_id="bench", actor_id=index % 4, chunk_index=index, obs=obs,
            actions=rng.standard_normal((CHUNK_STEPS, n_actions)).astype(np.float32),
            log_probs=rng.normal(-5, 1, CHUNK_STEPS).astype(np.float32),
            values=rng.standard_normal(CHUNK_STEPS).astype(np.float32),
            rewards=rng.standard_normal(CHUNK_STEPS).astype(np.float32),
            terminated=rng.random(CHUNK_STEPS) < 0.01,
        ))
    return chunks


def time_ours(shapes, n_actions, chunks, cfg: LearnerConfig, device) -> tuple[float, float, float]:
    """-> (wall and CPU seconds of the update alone, wall seconds of batch assembly incl. GAE), as the
    learner runs them; building the policy is timed in neither."""
    torch.manual_seed(0)
    policy = build_policy(shapes, n_actions, cfg).to(device)
    optimizer = make_optimizer(policy, cfg)
    start = time.perf_counter()
    keep = [np.ones(len(chunk.actions), bool) for chunk in chunks]
    batch = assemble_batch(chunks, keep, 0, cfg.gamma, cfg.gae_lambda, device)
    assembled, cpu = time.perf_counter(), time.process_time()
    ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - assembled, time.process_time() - cpu, assembled - start


def sb3_model(shapes, n_actions, cfg: LearnerConfig, device):
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class PaperExtractor(BaseFeaturesExtractor):
        """The same trunk as protocol.policy: stacked images through the CNN, vectors through 16 units."""

        def __init__(self, observation_space: gym.spaces.Dict, image_features: int = 256) -> None:
            super().__init__(observation_space, image_features + cfg.vector_features)
            self.image_keys = [k for k in IMAGE_KEYS if k in observation_space.spaces]
            self.vector_keys = sorted(k for k in observation_space.spaces if k not in IMAGE_KEYS)
            channels = sum(observation_space[k].shape[0] for k in self.image_keys)
            height, width = observation_space["rgb"].shape[1:]
            self.cnn = nn.Sequential(
                nn.Conv2d(channels, 32, 8, stride=4), nn.ReLU(), nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
                nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(), nn.Flatten(),
            )
            with torch.no_grad():
                flat = self.cnn(torch.zeros(1, channels, height, width)).shape[1]
            self.image_head = nn.Sequential(nn.Linear(flat, image_features), nn.ReLU())
            vector_size = sum(int(np.prod(observation_space[k].shape)) for k in self.vector_keys)
            self.vector_head = nn.Sequential(nn.Linear(vector_size, cfg.vector_features), nn.ReLU())

        def forward(self, obs: dict) -> torch.Tensor:  # SB3 has already scaled images to [0, 1]
            images = torch.cat([obs[k] for k in self.image_keys], dim=1)
            vectors = torch.cat([obs[k].flatten(1) for k in self.vector_keys], dim=1)
            return torch.cat([self.image_head(self.cnn(images)), self.vector_head(vectors)], dim=1)

    space = gym.spaces.Dict({
        k: gym.spaces.Box(0, 255, s, np.uint8) if len(s) == 3 else gym.spaces.Box(-np.inf, np.inf, s, np.float32)
        for k, s in shapes.items()
    })

    class ShapeOnlyEnv(gym.Env):
        observation_space = space
        action_space = gym.spaces.Box(-1, 1, (n_actions,), np.float32)

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, False, False, {}

    model = PPO(
        "MultiInputPolicy", ShapeOnlyEnv(), n_steps=cfg.steps_per_update, batch_size=cfg.minibatch_size,
        n_epochs=cfg.epochs, learning_rate=cfg.learning_rate, clip_range=cfg.clip_range,
        ent_coef=cfg.entropy_coef, vf_coef=cfg.value_coef, max_grad_norm=cfg.max_grad_norm,
        gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, device=device, seed=0,
        policy_kwargs=dict(features_extractor_class=PaperExtractor, activation_fn=nn.Tanh,
                           net_arch=dict(pi=[cfg.hidden] * 2, vf=[cfg.hidden] * 2)),
    )
    model.set_logger(configure(folder=None, format_strings=[]))
    return model


def fill_sb3_buffer(model, chunks) -> None:
    """SB3's rollout buffer filled from the same chunks, with its returns and advantages: what its
    collection does before an update, as our batch assembly is."""
    buffer = model.rollout_buffer
    buffer.reset()
    steps = buffer.buffer_size
    for key in buffer.observations:
        buffer.observations[key][:, 0] = np.concatenate([c.obs[key] for c in chunks])[:steps]
    buffer.actions[:, 0] = np.concatenate([c.actions for c in chunks])[:steps]
    buffer.rewards[:, 0] = np.concatenate([c.rewards for c in chunks])[:steps]
    buffer.values[:, 0] = np.concatenate([c.values for c in chunks])[:steps]
    buffer.log_probs[:, 0] = np.concatenate([c.log_probs for c in chunks])[:steps]
    buffer.episode_starts[:, 0] = 0.0
    buffer.pos, buffer.full = steps, True
    buffer.compute_returns_and_advantage(torch.zeros(1), np.zeros(1, bool))
    model._current_progress_remaining = 1.0


def train_sb3(model) -> None:
    model.train()
    if model.device.type == "cuda":
        torch.cuda.synchronize()


def time_sb3(model, chunks) -> tuple[float, float]:
    """Fill the rollout buffer from the same chunks, then -> wall and CPU seconds of ``PPO.train`` alone."""
    fill_sb3_buffer(model, chunks)
    start, cpu = time.perf_counter(), time.process_time()
    train_sb3(model)
    return time.perf_counter() - start, time.process_time() - cpu


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def add_update_shape(parser: argparse.ArgumentParser) -> None:
    """The update's shape: the options of every benchmark that runs these two sides."""
    parser.add_argument("--image-size", type=int, default=84, help="image side (paper: 224)")
    parser.add_argument("--steps", type=int, default=512, help="samples per update (paper: 2048 x 4 envs)")
    parser.add_argument("--minibatch", type=int, default=64, help="minibatch size (paper: 64)")
    parser.add_argument("--epochs", type=int, default=2, help="epochs per update (paper: 10)")
    parser.add_argument("--hidden", type=int, default=512, help="head width (paper: 512)")


def update_inputs(args: argparse.Namespace) -> tuple[dict, int, LearnerConfig, list[TrajectoryChunk]]:
    """-> (observation shapes, action width, the learner's settings, the batch as chunks) of ``add_update_shape``'s options."""
    env = EnvConfig(image_size=args.image_size, goal_mode="mask")
    shapes, n_actions = observation_shapes(env), action_dim(env)
    cfg = LearnerConfig(steps_per_update=args.steps, minibatch_size=args.minibatch, epochs=args.epochs,
                        hidden=args.hidden)
    return shapes, n_actions, cfg, fake_chunks(shapes, n_actions, args.steps, np.random.default_rng(0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_update_shape(parser)
    parser.add_argument("--repeats", type=int, default=5, help="alternating runs of each; the fastest reported")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (0: torch's default); 1 is steadier on a loaded machine")
    parser.add_argument("--malloc-keep-mib", type=int, default=0,
                        help="keep freed memory up to this size, for both sides (learner.malloc_keep_mib; "
                             "0: glibc's defaults)")
    parser.add_argument("--device", default="auto", help="'auto' (CUDA when present), 'cpu' or 'cuda'")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as one flat JSON object")
    args = parser.parse_args()
    if args.steps % CHUNK_STEPS:
        parser.error(f"--steps must be a multiple of {CHUNK_STEPS} (the chunk size)")

    if args.threads:
        torch.set_num_threads(args.threads)
    from learner.memory import keep_freed_memory
    malloc_note = keep_freed_memory(args.malloc_keep_mib)
    print(malloc_note, "(both sides)")
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if args.device == "auto" else args.device))
    shapes, n_actions, cfg, chunks = update_inputs(args)
    model = sb3_model(shapes, n_actions, cfg, device)
    ours_params = parameter_count(build_policy(shapes, n_actions, cfg))
    sb3_params = parameter_count(model.policy)

    low = dataclasses.replace(cfg, precision="bfloat16")
    for warm_cfg in (cfg, low):  # first calls pay for kernel selection
        time_ours(shapes, n_actions, chunks[:1], dataclasses.replace(warm_cfg, steps_per_update=CHUNK_STEPS,
                                                                     epochs=1), device)
    plain_linear = dataclasses.replace(cfg, onednn_linear="off")  # PyTorch's own nn.Linear (MKL on the CPU)
    runs: dict[str, list[float]] = {"ours": [], "ours_bf16": [], "ours_mkl_linear": [], "sb3": []}
    # This process's CPU seconds per run as well: on a machine shared with other jobs the wall
    # times of alternating runs swing several-fold, their CPU much less.
    cpu_runs: dict[str, list[float]] = {side: [] for side in runs}
    assembly = []
    for _ in range(args.repeats):  # alternating, so load on the machine hits every side alike
        for side, side_cfg in (("ours", cfg), ("ours_bf16", low), ("ours_mkl_linear", plain_linear)):
            update_s, update_cpu_s, assemble_s = time_ours(shapes, n_actions, chunks, side_cfg, device)
            runs[side].append(update_s)
            cpu_runs[side].append(update_cpu_s)
            if side == "ours":
                assembly.append(assemble_s)
        update_s, update_cpu_s = time_sb3(model, chunks)
        runs["sb3"].append(update_s)
        cpu_runs["sb3"].append(update_cpu_s)

    samples = args.steps * args.epochs
    figures: dict = {
        "device": str(device), "torch_threads": torch.get_num_threads(),
        "malloc_keep_mib": args.malloc_keep_mib, "malloc": malloc_note,
        "image_size": args.image_size, "steps_per_update": args.steps, "minibatch": args.minibatch,
        "epochs": args.epochs, "hidden": args.hidden, "repeats": args.repeats,
        "ours_parameters": ours_params, "sb3_parameters": sb3_params,
        "ours_assembly_s": min(assembly), "runs_s": runs, "cpu_runs_s": cpu_runs,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(), "onednn_linear_auto": wanted("auto"),
    }
    for side, times in runs.items():
        figures[f"{side}_update_s"] = min(times)
        figures[f"{side}_update_s_median"] = statistics.median(times)
        figures[f"{side}_samples_per_s"] = samples / min(times)
    for side in ("ours", "ours_bf16", "ours_mkl_linear"):
        figures[f"ratio_{side}_over_sb3"] = figures[f"{side}_samples_per_s"] / figures["sb3_samples_per_s"]
        figures[f"ratio_{side}_over_sb3_median"] = statistics.median(runs["sb3"]) / statistics.median(runs[side])
    for side in ("ours", "ours_mkl_linear"):
        suffix = "" if side == "ours" else "_mkl_linear"
        figures[f"ratio_ours{suffix}_over_sb3_cpu_median"] = (statistics.median(cpu_runs["sb3"])
                                                              / statistics.median(cpu_runs[side]))
    figures["ours_with_assembly_samples_per_s"] = samples / (min(runs["ours"]) + min(assembly))
    figures["ratio_ours_with_assembly_over_sb3"] = (
        figures["ours_with_assembly_samples_per_s"] / figures["sb3_samples_per_s"])

    from rich.console import Console
    from rich.table import Table

    table = Table(title=(f"PPO update, {args.steps} samples x {args.epochs} epochs, minibatch {args.minibatch}, "
                         f"{args.image_size}px, heads 2x{args.hidden}, {device} ({torch.get_num_threads()} threads)"))
    for column in ("", "update s (fastest)", "samples/s", "parameters", "vs SB3"):
        table.add_column(column, justify="right")
    rows = [("ours: ppo_update (float32)", "ours", f"{ours_params:,}"),
            ("ours: ppo_update, learner.precision bfloat16", "ours_bf16", ""),
            ("ours: ppo_update, learner.onednn_linear off (nn.Linear's own kernels)", "ours_mkl_linear", ""),
            ("stable-baselines3 PPO.train (float32)", "sb3", f"{sb3_params:,}")]
    for label, side, params in rows:
        ratio = figures["sb3_samples_per_s"] and figures[f"{side}_samples_per_s"] / figures["sb3_samples_per_s"]
        table.add_row(label, f"{figures[f'{side}_update_s']:.2f}", f"{figures[f'{side}_samples_per_s']:.0f}",
                      params, f"{ratio:.2f}x")
    table.add_row("ours float32 incl. batch assembly + GAE",
                  f"{figures['ours_update_s'] + figures['ours_assembly_s']:.2f}",
                  f"{figures['ours_with_assembly_samples_per_s']:.0f}", "",
                  f"{figures['ratio_ours_with_assembly_over_sb3']:.2f}x")
    Console().print(table)
    print("all runs (s):", {side: [round(x, 3) for x in times] for side, times in runs.items()},
          f"| ratios of medians: float32 {figures['ratio_ours_over_sb3_median']:.2f}x, "
          f"bfloat16 {figures['ratio_ours_bf16_over_sb3_median']:.2f}x; of the CPU seconds' medians: float32 "
          f"{figures['ratio_ours_over_sb3_cpu_median']:.2f}x")
    if args.json:
        write_json(args.json, "ppo_update", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
