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
    with pytest.raises(ConfigError, match="'backend' = 'dino' is not allowed; choose one of 'oracle'.*DETECTOR_BACKENDS"):
        dataclasses.replace(DetectorConfig(), backend="dino")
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


# --- values checked by meaning (issue 30) ---------------------------------------------------


@pytest.mark.parametrize(
    "override, message",
    [
        ("learner.learning_rate=-1", "learner.learning_rate = -1.0 must be more than 0"),
        ("learner.gamma=1.5", "learner.gamma = 1.5 must be between 0 and 1"),
        ("detector.miss_prob=-0.1", "detector.miss_prob = -0.1 must be between 0 and 1"),
        ("zenoh.hub_port=70000", "zenoh.hub_port = 70000 must be between 0 and 65535"),
        ("run.total_steps=0", "run.total_steps = 0 must be 1 or more"),
        ("archive.rotate_mib=0", "archive.rotate_mib = 0.0 must be more than 0"),
        ("learner.learning_rate=nan", "learner.learning_rate = nan must be more than 0"),
    ],
)
def test_a_value_outside_its_declared_range_names_the_key_and_the_range(override: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(SystemConfig, None, [override])


def test_ranges_are_declared_on_the_fields_and_checked_however_a_section_is_made() -> None:
    from protocol.config import LearnerConfig

    rows = {key: type_name for key, type_name, _, _ in describe(SystemConfig)}
    assert rows["learner.learning_rate"] == "float, more than 0"
    assert rows["env.n_objects"] == "int, between 1 and 5"
    with pytest.raises(ConfigError, match="learning_rate = -1.0 must be more than 0"):
        LearnerConfig(learning_rate=-1.0)
    assert LearnerConfig(learning_rate=1e-3).learning_rate == 1e-3
    assert load_config(SystemConfig, None, ["learner.epochs=0"]).learner.epochs == 0, "0 epochs: benchmarks"


def test_a_whole_float_fills_an_int_field_and_a_fraction_does_not() -> None:
    config = load_config(SystemConfig, None, ["run.total_steps=1e6", "actors.count=4.0"])
    assert config.run.total_steps == 1_000_000 and type(config.run.total_steps) is int
    assert config.actors.count == 4 and type(config.actors.count) is int
    with pytest.raises(ConfigError, match="'run.total_steps' must be an integer, got 1000000.5"):
        load_config(SystemConfig, None, ["run.total_steps=1000000.5"])


def test_one_locator_string_is_a_list_of_one() -> None:
    config = load_config(SystemConfig, None, ["zenoh.connect=tcp/host:7447", "zenoh.listen='tcp/0.0.0.0:7447'"])
    assert config.zenoh.connect == ["tcp/host:7447"]
    assert config.zenoh.listen == ["tcp/0.0.0.0:7447"]
    both = load_config(SystemConfig, None, ['zenoh.connect=["tcp/a:7447", "tcp/b:7447"]'])
    assert both.zenoh.connect == ["tcp/a:7447", "tcp/b:7447"]


@pytest.mark.parametrize(
    "override, suggestion",
    [
        ("learner.learning_rte=1e-3", "did you mean 'learner.learning_rate'?"),
        ("actors.cout=3", "did you mean 'actors.count'?"),
        ("lerner.epochs=1", "did you mean 'learner'?"),
    ],
)
def test_an_unknown_key_suggests_the_closest_name(override: str, suggestion: str) -> None:
    with pytest.raises(ConfigError, match=f"unknown key .*; {suggestion}"):
        load_config(SystemConfig, None, [override])


def test_cross_field_checks_still_hold() -> None:
    with pytest.raises(ConfigError, match="larger than"):
        load_config(SystemConfig, None, ["learner.minibatch_size=4096", "learner.steps_per_update=2048"])
    with pytest.raises(ConfigError, match="object set has only 3 objects"):
        load_config(SystemConfig, None, ["env.objects='ood'", "env.n_objects=4"])


# --- one way to build a config, frozen after (issue 33) --------------------------------------


def test_a_built_config_is_not_changed_in_place_but_replaced_through_the_checks() -> None:
    import dataclasses

    from protocol.config_loading import with_settings

    config = load_config(SystemConfig)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.zenoh.mode = "router"  # type: ignore[misc]
    routed = with_settings(config, {"zenoh.mode": "router", "actors.mask_sync": "gt_local"})
    assert (routed.zenoh.mode, config.zenoh.mode) == ("router", "peer")
    assert routed.env.mask_source == "gt", "derived values are derived again"
    with pytest.raises(ConfigError, match="'zenoh.mode' = 'hub' is not allowed"):
        with_settings(config, {"zenoh.mode": "hub"})
    with pytest.raises(ConfigError, match="larger than"):
        with_settings(config, {"learner.minibatch_size": 4096})


@pytest.mark.parametrize(
    "override, message",
    [
        ("detector.device='tpu'", "detector.device = 'tpu' is not a device; use 'auto', 'cpu', 'cuda' or 'cuda:N'"),
        ("run.id=''", "run.id = '' is not a run id; it must be non-empty and free of '/'"),
        ("detector.refuse_kind='timeout'", "'detector.refuse_kind' = 'timeout' is not allowed; choose one of "
                                           "'bad_request', 'deadline', 'overloaded', 'backend', 'shutdown', 'never_answer'"),
    ],
)
def test_choices_and_patterns_declared_on_the_field_name_the_key_value_and_what_is_allowed(override, message) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        load_config(SystemConfig, None, [override])
    assert load_config(SystemConfig, None, ["detector.device='cuda:1'"]).detector.device == "cuda:1"
    rows = {key: type_name for key, type_name, _, _ in describe(SystemConfig)}
    assert rows["detector.device"] == "str, a device"
    assert rows["detector.backend"].startswith("str, one of 'oracle', 'noisy_oracle'")


def test_a_backend_is_one_row_its_settings_and_factory_checked_as_it_is_declared() -> None:
    from protocol.config import DETECTOR_BACKENDS, BackendSpec, backends_reading, declare_backend

    with pytest.raises(ConfigError, match=r"reads settings detector.\{miss_rate\} that DetectorConfig does not have"):
        declare_backend(BackendSpec("typo", "x.y:build", ("miss_rate",), needs_ground_truth=True, needs_frame=False))
    with pytest.raises(ConfigError, match="must name 'module:attribute'"):
        declare_backend(BackendSpec("typo", "x.y.build", (), needs_ground_truth=True, needs_frame=False))
    assert "typo" not in DETECTOR_BACKENDS
    assert backends_reading("refuse_prob") == ["refusing"]
    assert set(backends_reading("seed")) == {"noisy_oracle", "refusing"}
