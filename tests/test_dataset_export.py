"""`gcrl export --format minari`: a real launch's archive, read back with Minari's own loader,
equals what ``protocol.archive.iter_episodes`` reads; the shipped Foxglove layout names
topics the archive really has; ``gcrl demo --archive`` archives the expert."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import minari  # the dev extra has it (`bash deploy/setup.sh dev`), so CI runs these
import numpy as np
import pytest

from deploy.cli import main as gcrl
from deploy.launch import free_port
from protocol.archive import iter_episodes, read_infos
from testkit.launching import finish, launch


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real launch (detector service with the oracle, learner, one actor), a few episodes archived."""
    tmp = tmp_path_factory.mktemp("launch")
    proc = launch(tmp, "exp", ["actors.count=1", "run.total_steps=256", "run.time_budget_s=90",
                               f"zenoh.hub_port={free_port()}"])
    out = finish(proc, 150)
    assert proc.returncode == 0, out[-4000:]
    assert [i for i in read_infos(tmp / "exp") if i.complete], "the launch archived no finished episode"
    return tmp / "exp"


def _export(run: Path, out: Path, *flags: str) -> int:
    return gcrl(["export", str(run), "--format", "minari", "--out", str(out), *flags])


def test_minari_export_reads_back_equal_with_minari_load_dataset(run_dir, tmp_path, monkeypatch, capsys):
    from actors.sim import ReachGraspEnv
    from protocol.config import SystemConfig
    from protocol.config_loading import from_dict, read_toml

    assert _export(run_dir, tmp_path / "datasets") == 0
    printed = capsys.readouterr().out
    assert f"MINARI_DATASETS_PATH={tmp_path / 'datasets'}" in printed and "gcrl/exp-v0" in printed
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    dataset = minari.load_dataset("gcrl/exp-v0")

    archived = list(iter_episodes(run_dir))
    assert dataset.total_episodes == len(archived) and len(archived) >= 1
    assert dataset.total_steps == sum(len(e.actions) for e in archived)
    env = ReachGraspEnv(from_dict(SystemConfig, read_toml(run_dir / "config.toml")).env)
    assert dataset.observation_space == env.observation_space and dataset.action_space == env.action_space
    env.close()
    metadata = list(dataset.storage.get_episode_metadata(range(dataset.total_episodes)))
    for want, got, meta in zip(archived, dataset.iterate_episodes(), metadata, strict=True):
        assert len(got) == len(want.actions)
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.rewards, want.rewards)
        np.testing.assert_array_equal(got.terminations, want.terminated)
        np.testing.assert_array_equal(got.truncations, want.truncated)
        for key in ("rgb", "goal_mask", "proprio"):  # T+1 observations, lossless
            np.testing.assert_array_equal(got.observations[key], want.observations[key])
        np.testing.assert_array_equal(got.infos["policy_version"][1:], want.policy_versions)
        np.testing.assert_array_equal(got.infos["mask_age"][1:], want.mask_age)
        s = want.summary
        assert (meta["goal"], meta["prompt"], bool(meta["success"]), meta["mask_source"]) == \
            (s.goal, s.prompt, s.success, "gt")
        assert (meta["policy_version_first"], meta["policy_version_last"]) == want.info.policy_versions
        assert json.loads(meta["objects"]) == s.objects and meta["seed"] == s.seed


def test_filters_existing_target_lerobot_and_missing_extra(run_dir, tmp_path, monkeypatch, capsys):
    infos = read_infos(run_dir, include_incomplete=True)
    done = [k for k, i in enumerate(infos) if i.complete]
    goal = infos[done[0]].summary.goal
    out = tmp_path / "filtered"
    assert _export(run_dir, out, "--goal", goal, "--episodes", *map(str, done), "--dataset-id", "gcrl/goal-v1") == 0
    by_goal = minari.MinariDataset(out / "gcrl/goal-v1/data")
    assert by_goal.total_episodes == sum(infos[k].summary.goal == goal for k in done)
    wins = sum(infos[k].summary.success for k in done)  # an early policy often has none: then a clear refusal
    assert _export(run_dir, out, "--only-success", "--dataset-id", "gcrl/wins-v0") == (0 if wins else 2)
    assert (out / "gcrl/wins-v0").exists() == (wins > 0)
    if wins:
        assert minari.MinariDataset(out / "gcrl/wins-v0/data").total_episodes == wins
    else:
        assert "no finished episode" in capsys.readouterr().err
    capsys.readouterr()

    assert _export(run_dir, out, "--dataset-id", "gcrl/goal-v1") == 2
    assert "already exists" in capsys.readouterr().err
    assert _export(run_dir, out, "--episodes", "999") == 2
    assert "not in 0.." in capsys.readouterr().err
    assert gcrl(["export", str(run_dir), "--format", "lerobot", "--out", str(out)]) == 2
    assert "torch<2.11" in capsys.readouterr().err
    assert gcrl(["export", str(run_dir), "--out", str(out / "a.png")]) == 2  # video needs --episode
    assert "--episode K" in capsys.readouterr().err

    monkeypatch.setitem(sys.modules, "minari", None)  # as if the extra were not installed
    assert _export(run_dir, tmp_path / "none") == 2
    err = capsys.readouterr().err
    assert "pip install -e '.[minari]'" in err and "Traceback" not in err


def test_foxglove_layout_parses_and_names_topics_the_archive_writes(run_dir, capsys):
    from mcap.reader import make_reader

    from deploy.foxglove_layout import LAYOUT_PATH, layout_topics, load_layout

    layout = load_layout()
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(layout)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    kinds = {panel.split("!")[0] for panel in layout["configById"]}
    assert {"Image", "Plot"} <= kinds
    plotted = {p["value"].split(".", 1)[1] for c in layout["configById"].values() for p in c.get("paths", [])}
    assert {"reward", "value", "policy_version", "mask_age"} <= plotted

    written: set[str] = set()
    for file in sorted((run_dir / "rollouts").glob("*.mcap")):
        with open(file, "rb") as f:
            written |= {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert layout_topics(layout) <= written, layout_topics(layout) - written
    first_step = json.loads(next(iter(
        m.data for _, _, m in make_reader(open(sorted((run_dir / "rollouts").glob("*.mcap"))[0], "rb"))
        .iter_messages(topics=["/actor0/env0/step"]))))
    assert plotted <= set(first_step)  # the plotted fields are fields of the step record

    assert gcrl(["inspect", str(run_dir)]) == 0
    assert str(LAYOUT_PATH) in capsys.readouterr().out


def test_demo_archives_the_expert_and_exports_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    archive = tmp_path / "expert"
    assert gcrl(["demo", "--archive", str(archive), "--episodes", "2", "--n-objects", "1", "--control",
                 "ee_delta", "--image-size", "32", "--max-steps", "80"]) == 0
    assert "success 2/2" in capsys.readouterr().out
    assert _export(archive, tmp_path / "ds") == 0
    printed = capsys.readouterr().out
    assert "start-up" in printed and "s per 1,000 steps" in printed  # the export's own pace, start-up apart
    dataset = minari.MinariDataset(tmp_path / "ds/gcrl/expert-v0/data")
    archived = list(iter_episodes(archive))
    assert dataset.total_episodes == 2
    for want, got in zip(archived, dataset.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(got.actions, want.actions)
        np.testing.assert_array_equal(got.observations["goal_mask"], want.observations["goal_mask"])
        assert got.terminations[-1] and want.summary.success
        assert (got.infos["mask_age"] == 0).all()  # ground-truth masks from the env, fresh every step
    assert {m["mask_source"] for m in dataset.storage.get_episode_metadata(range(2))} == {"gt"}


RECOVER = """
import sys
import minari
import numpy as np
dataset = minari.MinariDataset(sys.argv[1])
env = dataset.recover_environment()
assert env.spec.id == "gcrl/ReachGrasp-v0", env.spec
assert env.observation_space == dataset.observation_space and env.action_space == dataset.action_space
episode = next(dataset.iterate_episodes())
obs, info = env.reset(seed=int(next(iter(dataset.storage.get_episode_metadata([0])))["seed"]))
np.testing.assert_array_equal(obs["proprio"], episode.observations["proprio"][0])  # the archived episode's start
obs, reward, terminated, truncated, info = env.step(episode.actions[0])
assert np.isfinite(reward) and obs["goal_mask"].max() == 255, reward
env.close()
print("recovered", env.spec.kwargs["n_objects"], env.spec.kwargs["image_size"])
"""


def test_the_dataset_recovers_its_env_in_a_fresh_process(tmp_path, monkeypatch, capsys):
    """``recover_environment()`` (Minari's own) makes gcrl/ReachGrasp-v0 with the run's env config,
    in a process that never imported gcrl: the same spaces, and the archived episode's first
    observation from its seed."""
    import subprocess

    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    archive = tmp_path / "expert"
    assert gcrl(["demo", "--archive", str(archive), "--episodes", "1", "--n-objects", "2", "--control",
                 "ee_delta", "--image-size", "32", "--max-steps", "40"]) == 0
    assert _export(archive, tmp_path / "ds") == 0
    capsys.readouterr()
    done = subprocess.run([sys.executable, "-c", RECOVER, str(tmp_path / "ds/gcrl/expert-v0/data")],
                          capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == ["recovered", "2", "32"]
