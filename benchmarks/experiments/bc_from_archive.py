"""Behaviour cloning from the archive, end to end: the proof that an export is usable.

1. The scripted expert (``actors.sim.ScriptedGrasper``) plays ``--episodes`` episodes of
   the ``cpu_learn`` task (ee_delta control, one object, 48 px camera, ground-truth masks)
   and they are archived as an actor archives its own (``actors/expert_archive.py``).
2. ``gcrl export ARCHIVE --format minari`` turns the archive into a Minari dataset (timed:
   seconds per 1,000 steps).
3. The project's policy network (``protocol.policy``, as ``cpu_learn`` builds it) is fitted
   to the expert's actions, reading the dataset through ``minari.load_dataset`` only:
   mean action vs expert action, mean squared error.
4. The fit is saved as a learner checkpoint (``learner.checkpoint.save_checkpoint``) and
   evaluated by ``gcrl eval`` (mean actions), beside the expert on held-out seeds.

    .venv/bin/python -m benchmarks.experiments.bc_from_archive                      # about 4 minutes on 2 cores
    .venv/bin/python -m benchmarks.experiments.bc_from_archive --json results/benchmarks/bc_from_archive.json

Needs the ``minari`` extra (``.venv/bin/pip install -e '.[minari]'``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.record import ROOT


def task_config(work: Path, run_id: str, max_steps: int):
    """The cpu_learn task, its masks from the env's ground truth (no detector service)."""
    from protocol.config import SystemConfig
    from protocol.config_loading import apply_overrides, from_dict, read_toml

    data = apply_overrides(read_toml(ROOT / "deploy/configs/cpu_learn.toml"), [
        f"run.id='{run_id}'", f"run.dir='{work / run_id}'", f"env.max_steps={max_steps}",
        "actors.mask_sync='gt_local'", "archive.rotate_episodes=50"])
    return from_dict(SystemConfig, data)


def expert_success_on_fresh_seeds(config, episodes: int, first_seed: int) -> float:
    """The expert's success on seeds it was not recorded on, in the task BC is evaluated in."""
    from actors.sim import ReachGraspEnv, ScriptedGrasper

    env, expert, wins = ReachGraspEnv(config.env), ScriptedGrasper(), 0
    for k in range(episodes):
        env.reset(seed=first_seed + k)
        expert.reset(env)
        while True:
            _, _, terminated, truncated, info = env.step(expert.act(env))
            if terminated or truncated:
                break
        wins += bool(info["success"])
    env.close()
    return wins / episodes


def load_through_minari(datasets_root: Path, dataset_id: str):
    """(observations by key, actions) of every step, read with minari.load_dataset."""
    import minari
    import numpy as np

    os.environ["MINARI_DATASETS_PATH"] = str(datasets_root)
    dataset = minari.load_dataset(dataset_id)
    obs: dict[str, list] = {}
    actions = []
    for episode in dataset.iterate_episodes():  # one episode in memory at a time, as Minari reads them
        steps = len(episode.actions)
        for key, value in episode.observations.items():
            obs.setdefault(key, []).append(value[:steps])  # observation[t] is what action[t] saw
        actions.append(episode.actions)
    return dataset, {k: np.concatenate(v) for k, v in obs.items()}, np.concatenate(actions)


def behaviour_clone(config, obs, actions, epochs: int, batch: int, seed: int):
    """Fit the policy's mean action to the expert's; returns (policy, optimizer, per-epoch losses)."""
    import numpy as np
    import torch

    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    torch.manual_seed(seed)
    policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner)
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    tensors = {k: torch.as_tensor(v) for k, v in obs.items() if k in policy.obs_shapes}
    target = torch.as_tensor(actions, dtype=torch.float32)
    rng = np.random.default_rng(seed)
    losses = []
    for _ in range(epochs):
        order = torch.as_tensor(rng.permutation(len(target)))
        total = 0.0
        for start in range(0, len(order), batch):
            idx = order[start : start + batch]
            mean, _, _ = policy({k: v[idx] for k, v in tensors.items()})
            loss = torch.nn.functional.mse_loss(mean, target[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(target))
    with torch.no_grad():  # the Gaussian's spread: the fit's residual per action dimension
        mean, _, _ = policy(tensors)
        policy.log_std.copy_(((mean - target) ** 2).mean(0).sqrt().clamp_min(1e-3).log())
    return policy, optimizer, losses


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="runs/bc_from_archive", help="directory for the archive, dataset, checkpoint")
    parser.add_argument("--episodes", type=int, default=200, help="expert episodes archived (default 200)")
    parser.add_argument("--max-steps", type=int, default=100, help="episode step limit (cpu_learn: 100)")
    parser.add_argument("--epochs", type=int, default=40, help="passes over the dataset (default 40)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--eval-episodes", type=int, default=100, help="episodes of gcrl eval (default 100)")
    parser.add_argument("--torch-threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the figures here (benchmarks/record.py's format)")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import shutil

    import torch

    from actors.expert_archive import archive_expert_episodes
    from deploy.cli import main as gcrl
    from learner.checkpoint import save_checkpoint
    from protocol.config_loading import to_dict

    torch.set_num_threads(args.torch_threads)
    work = (ROOT / args.work) if not Path(args.work).is_absolute() else Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    expert_cfg = task_config(work, "expert", args.max_steps)

    started = time.perf_counter()
    summaries = archive_expert_episodes(expert_cfg, work / "expert", args.episodes, seed=args.seed)
    archive_s = time.perf_counter() - started
    archived_steps = sum(s.length for s in summaries)
    expert_archived_rate = sum(s.success for s in summaries) / len(summaries)
    print(f"expert: {len(summaries)} episodes, {archived_steps} steps archived in {archive_s:.0f} s; "
          f"success {expert_archived_rate:.2f}")

    dataset_id = "gcrl/expert-v0"
    started = time.perf_counter()
    code = gcrl(["export", str(work / "expert"), "--format", "minari", "--out", str(work / "minari"),
                 "--dataset-id", dataset_id, "--only-success"])
    export_s = time.perf_counter() - started
    if code != 0:
        print(f"export failed with code {code}", file=sys.stderr)
        return code

    dataset, obs, actions = load_through_minari(work / "minari", dataset_id)
    export_per_1000 = 1000 * export_s / dataset.total_steps
    print(f"export: {dataset.total_episodes} episodes, {dataset.total_steps} steps in {export_s:.2f} s "
          f"= {export_per_1000:.2f} s per 1,000 steps")

    started = time.perf_counter()
    policy, optimizer, losses = behaviour_clone(expert_cfg, obs, actions, args.epochs, args.batch, args.seed)
    train_s = time.perf_counter() - started
    print(f"behaviour cloning: {args.epochs} epochs over {len(actions)} steps in {train_s:.0f} s; "
          f"MSE {losses[0]:.4f} -> {losses[-1]:.4f}")

    bc_cfg = task_config(work, "bc", args.max_steps)
    checkpoint = save_checkpoint(work / "bc", policy, optimizer,
                                 {"version": 1, "updates": args.epochs, "env_steps": 0, "wall_s": train_s},
                                 to_dict(bc_cfg))
    started = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", str(checkpoint), "--episodes",
                           str(args.eval_episodes), "--deterministic", "--json"],
                          cwd=ROOT, capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"))
    eval_s = time.perf_counter() - started
    if proc.returncode != 0:
        print(proc.stdout[-3000:], proc.stderr[-3000:], file=sys.stderr)
        return proc.returncode
    result = json.loads(proc.stdout)
    bc_rate = result["success"]["rate"]
    expert_rate = expert_success_on_fresh_seeds(expert_cfg, args.eval_episodes, first_seed=100_000)
    print(f"gcrl eval ({args.eval_episodes} episodes, mean actions, {eval_s:.0f} s): BC success "
          f"{bc_rate:.2f} [{result['success']['ci_low']:.2f}, {result['success']['ci_high']:.2f}], "
          f"touched {result['touched']['rate']:.2f}; scripted expert on {args.eval_episodes} fresh seeds "
          f"{expert_rate:.2f}")
    figures = {
        "task": "cpu_learn: ee_delta, 1 object (train set), 48 px, gt masks, "
                f"{args.max_steps}-step episodes",
        "expert_episodes_archived": len(summaries), "expert_steps_archived": archived_steps,
        "expert_success_archived": expert_archived_rate, "expert_success_fresh_seeds": expert_rate,
        "dataset_episodes": dataset.total_episodes, "dataset_steps": dataset.total_steps,
        "export_s": export_s, "export_s_per_1000_steps": export_per_1000, "archive_s": archive_s,
        "bc_epochs": args.epochs, "bc_train_s": train_s, "bc_mse_first_epoch": losses[0],
        "bc_mse_last_epoch": losses[-1], "eval_episodes": result["episodes"], "eval_s": eval_s,
        "bc_success": bc_rate, "bc_success_ci": [result["success"]["ci_low"], result["success"]["ci_high"]],
        "bc_touched": result["touched"]["rate"], "bc_mean_length": result["episode_length"],
        "eval_deterministic": True, "torch_threads": args.torch_threads,
    }
    if args.json:
        from benchmarks.record import write_json

        write_json(args.json, "bc_from_archive", figures)
    return 0


if __name__ == "__main__":
    sys.exit(main())
