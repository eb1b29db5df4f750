"""The paper's own settings never rot: paper.toml, paper_async.toml and every arm of
paper_grid.toml resolve, say what the paper says, and train one tiny update on a CPU.

The detector arm runs the real GroundingDINO backend on a tiny random model saved the way
grounding-dino-tiny is, named through GCRL_DETECTOR_MODEL_DIR as a user would on a GPU box.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from deploy.experiment import load_spec
from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, load_config
from testkit.launching import launch_command

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "deploy/configs/paper.toml"
PAPER_GRID = ROOT / "deploy/experiments/paper_grid.toml"
# Small enough for CI: the paper's network, control and objects, tiny images and budgets.
TINY_PAPER = [
    "env.image_size=36", "env.detector_size=128", "env.max_steps=40", "actors.count=1",
    "actors.envs_per_actor=2", "actors.chunk_steps=64", "learner.steps_per_update=128",
    "learner.minibatch_size=64", "learner.epochs=1", "run.total_steps=256", "detector.max_wait_ms=2",
    "archive.enabled=false",
]


def grid_configs() -> dict[str, SystemConfig]:
    spec = load_spec(PAPER_GRID)
    return {run.mode: load_config(SystemConfig, spec.base_config, run.overrides)
            for run in spec.runs if run.seed == 0}


def test_paper_config_says_what_the_paper_says():
    config = load_config(SystemConfig, PAPER)
    assert (config.env.control, config.env.image_size, config.env.max_steps) == ("joint_velocity", 224, 250)
    assert config.actors.mask_sync == "block"  # the paper's loop is synchronous
    assert (config.learner.activation, config.learner.init) == ("relu", "sb3")
    assert config.detector.backend == "grounding_dino" and config.detector.max_box_area_frac == 1.0
    assert (config.detector.box_threshold, config.detector.text_threshold) == (0.55, 0.25)
    assert config.detector.model_dir == ""  # set per machine, never a path in a shared file

    variant = load_config(SystemConfig, ROOT / "deploy/configs/paper_async.toml")
    assert variant.actors.mask_sync == "latest" and variant.run.id == "paper_async"
    assert (variant.learner, variant.env, variant.detector) == (config.learner, config.env, config.detector)


def test_every_paper_grid_arm_resolves_with_the_papers_learning_rates():
    configs = grid_configs()
    assert set(configs) == {"onehot", "image", "gt_mask", "detector_mask"}
    assert configs["image"].learner.hidden == 1024 and configs["image"].learner.learning_rate == 2e-4
    assert configs["detector_mask"].learner.learning_rate == 2e-4
    assert configs["detector_mask"].actors.mask_sync == "block"
    assert configs["gt_mask"].env.mask_source == "gt"
    assert all(c.learner.activation == "relu" for c in configs.values())


def test_extends_merges_sections_and_names_a_cycle(tmp_path):
    (tmp_path / "base.toml").write_text('[run]\nid = "base"\ntotal_steps = 10\n[env]\nimage_size = 48\n')
    (tmp_path / "child.toml").write_text('extends = "base.toml"\n[run]\nid = "child"\n')
    config = load_config(SystemConfig, tmp_path / "child.toml")
    assert (config.run.id, config.run.total_steps, config.env.image_size) == ("child", 10, 48)
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(ConfigError, match="cycle"):
        load_config(SystemConfig, tmp_path / "a.toml")


@pytest.mark.slow
def test_every_paper_grid_arm_trains_one_tiny_update(tmp_path, tiny_grounding_dino):
    """All four arms launched at once (one CPU-second budget shared), each to its step budget."""
    from learner.checkpoint import load_checkpoint

    spec = load_spec(PAPER_GRID)
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1", GCRL_DETECTOR_MODEL_DIR=str(tiny_grounding_dino))
    launches = {}
    for run in (r for r in spec.runs if r.seed == 0):
        run_dir = tmp_path / run.name
        overrides = [o for o in run.overrides if not o.startswith(("run.dir=", "run.id="))]
        overrides += TINY_PAPER + [f"run.id='paper-{run.name}'", f"run.dir='{run_dir}'"]
        args = launch_command(spec.base_config, overrides)
        log = open(tmp_path / f"{run.mode}.out", "w")
        launches[run.mode] = (subprocess.Popen(args, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT),
                              run_dir, log)
    for mode, (proc, run_dir, log) in launches.items():
        try:
            code = proc.wait(timeout=280)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = "timeout"
        log.close()
        output = (tmp_path / f"{mode}.out").read_text()
        assert code == 0, f"paper_grid arm {mode}: launch ended with {code}\n{output[-3000:]}"
        rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
        assert len(rows) >= 2, f"arm {mode} trained no update:\n{output[-2000:]}"
        checkpoint = load_checkpoint(run_dir / "checkpoints/latest.pt")
        assert checkpoint["architecture"]["activation_id"] == 1, f"arm {mode} did not train ReLU heads"


def test_sb3_initialisation_is_orthogonal_and_keeps_the_network():
    import torch

    from protocol.config import LearnerConfig
    from protocol.policy import build_policy

    shapes = {"rgb": (3, 36, 36), "goal_mask": (1, 36, 36), "proprio": (15,)}
    policy = build_policy(shapes, 7, LearnerConfig(hidden=64, activation="relu", init="sb3"))
    assert isinstance(policy.policy_head[1], torch.nn.ReLU)
    first = policy.policy_head[0].weight  # 64 x 272: orthonormal rows scaled by sqrt(2)
    gram = first @ first.T
    assert torch.allclose(gram, 2 * torch.eye(64), atol=1e-4)
    assert float(policy.policy_head[-1].weight.norm()) < 0.05 and not policy.value_head[-1].bias.any()
    conv = policy.cnn[0].weight.flatten(1)  # 32 x (4*8*8)
    assert torch.allclose(conv @ conv.T, 2 * torch.eye(32), atol=1e-4)
    assert policy.architecture["activation_id"] == 1
