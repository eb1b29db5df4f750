"""The ``gcrl`` command line behaves as a new user expects (issue 30): ``gcrl config`` shows
what ``--set`` makes of a config or refuses it, ``--version``, ``--connect`` on every
command that starts a role."""

from __future__ import annotations

from pathlib import Path

import pytest
import tomllib

from deploy.cli import build_parser
from deploy.cli import main as gcrl
from protocol.config import SystemConfig
from protocol.config_loading import config_from_args, load_config
from protocol.exit_status import EXIT_CONFIG

ROOT = Path(__file__).resolve().parent.parent
LOCAL = ROOT / "deploy" / "configs" / "smoke.toml"


def test_config_with_set_prints_the_resolved_config(capsys) -> None:
    assert gcrl(["config", str(LOCAL), "--set", "actors.count=7", "--set", "run.total_steps=1e6"]) == 0
    shown = tomllib.loads(capsys.readouterr().out)
    assert shown["actors"]["count"] == 7
    assert shown["run"]["total_steps"] == 1_000_000
    assert gcrl(["config", "--set", "learner.epochs=3"]) == 0, "--set alone, on the defaults"
    assert tomllib.loads(capsys.readouterr().out)["learner"]["epochs"] == 3
    assert gcrl(["config", str(LOCAL)]) == 0, "a file alone: what it resolves to"
    assert tomllib.loads(capsys.readouterr().out)["run"]["id"]


def test_config_with_an_unknown_or_impossible_setting_fails_and_says_why(capsys) -> None:
    assert gcrl(["config", str(LOCAL), "--set", "actors.cout=3"]) == EXIT_CONFIG
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "unknown key 'actors.cout'; did you mean 'actors.count'?" in captured.err
    assert gcrl(["config", "--set", "learner.learning_rate=-1"]) == EXIT_CONFIG
    assert "learner.learning_rate = -1.0 must be more than 0" in capsys.readouterr().err


def test_config_without_arguments_lists_every_setting_with_its_range(capsys) -> None:
    assert gcrl(["config"]) == 0
    out = capsys.readouterr().out
    assert "learner.learning_rate (float, more than 0) = 0.0003" in out
    assert "env.n_objects (int, between 1 and 5) = 5" in out


def test_version_is_the_package_version(capsys) -> None:
    expected = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    with pytest.raises(SystemExit) as stop:
        gcrl(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"gcrl {expected}"


@pytest.mark.parametrize("command", ["actor", "learner", "detector", "router", "launch"])
def test_every_role_command_takes_connect(command: str, capsys) -> None:
    with pytest.raises(SystemExit):
        gcrl([command, "--help"])
    assert "--connect ENDPOINT" in capsys.readouterr().out
    args = build_parser(only=command).parse_args(
        [command, str(LOCAL), "--connect", "tcp/10.0.0.5:7447", "--connect", "tcp/10.0.0.6:7447"])
    config = config_from_args(SystemConfig, args)
    assert config.zenoh.connect == ["tcp/10.0.0.5:7447", "tcp/10.0.0.6:7447"]
    plain = config_from_args(SystemConfig, build_parser(only=command).parse_args([command, str(LOCAL)]))
    assert plain.zenoh.connect == load_config(SystemConfig, LOCAL).zenoh.connect, "no --connect: the config's own"
