"""Configs: TOML + overrides build typed sections; bad keys and values are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.config import DetectorConfig, EnvConfig, SystemConfig
from protocol.config_loading import ConfigError, describe, load_config

CONFIGS = sorted((Path(__file__).parent.parent / "deploy" / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load(path: Path) -> None:
    config = load_config(SystemConfig, path)
    assert config.actors.count >= 1


def test_override_changes_actor_count_and_lists(tmp_path: Path) -> None:
    config = load_config(SystemConfig, CONFIGS[0], ["actors.count=8", 'env.objects=["apple","cup"]', "env.n_objects=2"])
    assert config.actors.count == 8
    assert config.env.objects == ["apple", "cup"]


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.colour=1", "unknown key 'env.colour'"),
        ("actors.count=0", "actors.count = 0"),
        ("actors.count='two'", "'actors.count' must be an integer"),
        ("env.goal_mode='depth'", "'onehot', 'image', 'mask'"),
        ("env.n_objects=6", "between 1 and 5"),
        ("env.objects=['apple','teapot']", "teapot"),
        ("learner.minibatch_size=9999", "larger than"),
        ("run.id='a/b'", "run.id"),
        ("nosuchsection.x=1", "unknown key 'nosuchsection'"),
        ("actors.device='gpu'", "actors.device = 'gpu' is not a device"),
        ("learner.device='cuda0'", "learner.device = 'cuda0' is not a device"),
    ],
)
def test_bad_settings_name_the_key(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
        load_config(SystemConfig, None, [override])


def test_bad_toml_file_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[env\nn_objects = 2")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(SystemConfig, bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(SystemConfig, tmp_path / "missing.toml")


def test_every_setting_has_help() -> None:
    rows = describe(SystemConfig)
    assert len(rows) > 50
    assert all(help_text for _, _, _, help_text in rows), [k for k, _, _, h in rows if not h]


def test_mask_sync_decides_mask_source() -> None:
    assert load_config(SystemConfig, None, ["actors.mask_sync='gt_local'"]).env.mask_source == "gt"
    assert load_config(SystemConfig, None, ["actors.mask_sync='latest'"]).env.mask_source == "external"
    assert EnvConfig().mask_source == "gt"


def test_values_are_checked_on_replace_and_by_hand_not_only_by_the_loader() -> None:
    import dataclasses

    with pytest.raises(ConfigError, match="'goal_mode' = 'mask_rgb' is not allowed"):
        dataclasses.replace(EnvConfig(), goal_mode="mask_rgb")
    with pytest.raises(ConfigError, match="'detector.backend' = 'dino' is not allowed"):
        dataclasses.replace(SystemConfig(), detector=DetectorConfig(backend="dino"))
    with pytest.raises(ConfigError, match="'max_steps' must be an integer"):
        EnvConfig(max_steps=2.5)


def test_mask_source_is_derived_without_editing_the_callers_env_config() -> None:
    env = EnvConfig()
    config = SystemConfig(env=env)
    assert config.env.mask_source == config.derived_mask_source == "external"
    assert env.mask_source == "gt", "the caller's EnvConfig was changed under it"
    onehot = load_config(SystemConfig, None, ["env.goal_mode='onehot'", "env.mask_source='external'"])
    assert onehot.env.mask_source == "external", "no mask is drawn: the env's own setting stands"


def test_an_unknown_key_or_value_in_an_eval_table_names_it(tmp_path) -> None:
    from deploy.experiment import load_spec

    (tmp_path / "base.toml").write_text("")
    head = '[experiment]\nname = "x"\nbase_config = "base.toml"\n[modes.a]\nset = []\n[[eval]]\n'
    for body, message in (('objcts = "train"\n', "unknown key 'eval\\[0\\].objcts'"),
                          ('mask_source = "oracle"\n', "'eval\\[0\\].mask_source' = 'oracle' is not allowed")):
        (tmp_path / "spec.toml").write_text(head + body)
        with pytest.raises(ConfigError, match=message):
            load_spec(tmp_path / "spec.toml")


def test_a_mode_may_run_fewer_seeds_than_the_grid(tmp_path) -> None:
    from deploy.experiment import load_spec

    (tmp_path / "base.toml").write_text("")
    head = '[experiment]\nname = "x"\nbase_config = "base.toml"\nseeds = [0, 1]\n[modes.a]\nset = []\n'
    (tmp_path / "spec.toml").write_text(head + "[modes.b]\nset = []\nseeds = [1]\n")
    assert [run.name for run in load_spec(tmp_path / "spec.toml").runs] == ["a-s0", "a-s1", "b-s1"]
    for body, message in (("seeds = [2]\n", "modes.b.seeds must be a list drawn from experiment.seeds"),
                          ("sed = [1]\n", r"\[modes.b\] may hold only")):
        (tmp_path / "spec.toml").write_text(head + "[modes.b]\nset = []\n" + body)
        with pytest.raises(ConfigError, match=message):
            load_spec(tmp_path / "spec.toml")


def test_the_goal_condition_and_the_frame_a_backend_needs_come_from_the_backend_table() -> None:
    def config(*sets: str) -> SystemConfig:
        return load_config(SystemConfig, None, list(sets))

    assert config("env.goal_mode='onehot'").goal_condition == "onehot"
    assert config("detector.backend='oracle'").goal_condition == "gt_mask"
    assert config("actors.mask_sync='gt_local'", "detector.backend='owlvit'").goal_condition == "gt_mask"
    assert config("detector.backend='noisy_oracle'").goal_condition == "detector_mask"
    small, full = config("detector.backend='noisy_oracle'"), config("detector.backend='grounding_dino'")
    assert small.detector_frame_size == small.env.image_size and full.detector_frame_size == full.env.detector_size
    with pytest.raises(ConfigError, match="'detector.backend' = 'yolo' is not allowed"):
        config("detector.backend='yolo'")
