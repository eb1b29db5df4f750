"""A fair Table 2: every policy is evaluated with the same mask timing, and the results say which."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.evaluate import eval_config, mask_timing
from deploy.report import make_report, timing_text
from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, load_config, to_dict
from protocol.messages import EpisodeSummary

CONFIGS = Path(__file__).resolve().parents[1] / "deploy" / "configs"


def trained_with(path: str, *overrides: str) -> dict:
    return to_dict(load_config(SystemConfig, CONFIGS / path, list(overrides)))


GT_TRAINED = trained_with("cpu_learn.toml")  # ground truth in the actor, fresh every step
DETECTOR_TRAINED = trained_with("slow_detector.toml", "actors.mask_tracking=lk", "detector.miss_prob=0.05")


def config_for(train: dict, **kwargs):
    config, notes, source, _ = eval_config(train, "ood", 1, "detector", False, 1, kwargs.pop("overrides", []),
                                           "/tmp/unused", **kwargs)
    assert source == "detector"
    return config, notes


def timing_of(config) -> tuple:
    return (config.actors.mask_sync, config.actors.mask_tracking, config.detector.latency_ms,
            config.detector.latency_per_image_ms)


def test_gt_and_detector_trained_policies_get_the_same_mask_timing():
    gt, gt_notes = config_for(GT_TRAINED)
    det, _ = config_for(DETECTOR_TRAINED)
    # by default: this frame's mask every step, however either policy trained
    assert timing_of(gt) == timing_of(det) == ("block", "off", 0.0, 0.0)
    assert any("mask_sync=block for every policy" in n for n in gt_notes)
    gt, _ = config_for(GT_TRAINED, mask_sync="latest", detector_latency_ms=120.0)
    det, _ = config_for(DETECTOR_TRAINED, mask_sync="latest", detector_latency_ms=120.0)
    assert timing_of(gt) == timing_of(det) == ("latest", "off", 120.0, 0.0)
    gt, _ = config_for(GT_TRAINED, mask_sync="bounded", overrides=["detector.latency_ms=40", "actors.max_mask_age=2"])
    assert (gt.actors.mask_sync, gt.actors.max_mask_age, gt.detector.latency_ms) == ("bounded", 2, 40.0)


def test_stale_timings_need_the_detector_latency_said():
    with pytest.raises(ConfigError, match="--detector-latency-ms"):
        config_for(DETECTOR_TRAINED, mask_sync="latest")  # not silently the 120 ms it trained with
    with pytest.raises(ConfigError, match="--detector-latency-ms"):  # nor when the timing comes by --set
        config_for(GT_TRAINED, overrides=["actors.mask_sync=latest"])
    with pytest.raises(ConfigError, match="--mask-sync 'sometimes'"):
        config_for(GT_TRAINED, mask_sync="sometimes")


def episode(length: int, mean_age: float) -> EpisodeSummary:
    return EpisodeSummary(actor_id=0, env_id=0, episode=0, seed=0, goal="cup", prompt="cup", objects=["cup"],
                          n_objects=1, episode_return=0.0, length=length, success=False, touched=False,
                          terminated=False, policy_version_first=0, policy_version_last=0, mean_mask_age=mean_age)


def test_the_recorded_timing_has_the_settings_and_the_mask_age_measured_per_step():
    config, _ = config_for(DETECTOR_TRAINED, mask_sync="bounded", detector_latency_ms=120.0)
    timing = mask_timing(config, [episode(10, 1.0), episode(30, 3.0)])
    assert timing == {"mask_sync": "bounded", "mean_mask_age": 2.5, "mask_tracking": "off",
                      "detector_backend": "noisy_oracle", "max_batch": 16, "max_wait_ms": 20.0, "gather": True,
                      "max_mask_age": 4,
                      "detector_latency_ms": 120.0, "detector_latency_per_image_ms": 0.0}
    assert timing_text({"mask_timing": timing}) == "bounded (at most 4 steps old), 120 ms a call, mean age 2.5 steps"
    assert timing_text({"mask_sync": "latest"}) == "latest (timing not recorded)"


def write_run(root: Path, name: str, mask_sync: str, backend: str, timing: dict) -> None:
    run = root / name
    (run / "eval" / "e").mkdir(parents=True)
    (run / "config.toml").write_text(f'[env]\ngoal_mode = "mask"\n[actors]\nmask_sync = "{mask_sync}"\n'
                                     f'[detector]\nbackend = "{backend}"\n')
    (run / "metrics.csv").write_text("env_steps,recent_episode_return\n100,1.0\n")
    result = {"objects": "train", "n_objects": 3, "mask_source": "detector", "deterministic": False, "episodes": 20,
              "touched": {"rate": 0.5}, "success": {"rate": 0.25}, "seconds": 1.0, "detector_backend": "noisy_oracle",
              "mask_sync": timing["mask_sync"], "mask_timing": timing,
              "detector": {"replies_judged": 0, "on_goal": 0.5, "on_distractor": 0.25, "missing": 0.25,
                           "failures_detector_on_goal": 1, "failures_detector_wrong": 2}}
    (run / "eval" / "e" / "result.json").write_text(json.dumps(result))


def test_the_report_says_each_rows_timing_and_flags_rows_that_differ(tmp_path):
    block = {"mask_sync": "block", "mean_mask_age": 0.0, "mask_tracking": "off", "detector_latency_ms": 0.0}
    latest = {"mask_sync": "latest", "mean_mask_age": 19.5, "mask_tracking": "off", "detector_latency_ms": 120.0}
    write_run(tmp_path / "same", "gt", "gt_local", "oracle", block)
    write_run(tmp_path / "same", "det", "latest", "noisy_oracle", block)
    make_report([tmp_path / "same"], tmp_path / "out_same")
    readme = (tmp_path / "out_same" / "README.md").read_text()
    assert "| mask timing |" in readme and readme.count("| block, mean age 0.0 steps |") == 2
    assert "Not comparable" not in readme
    write_run(tmp_path / "mixed", "gt", "gt_local", "oracle", block)
    write_run(tmp_path / "mixed", "det", "latest", "noisy_oracle", latest)
    make_report([tmp_path / "mixed"], tmp_path / "out_mixed")
    readme = (tmp_path / "out_mixed" / "README.md").read_text()
    assert "| latest, 120 ms a call, mean age 19.5 steps |" in readme
    assert "**Not comparable**" in readme and "`gcrl eval --mask-sync`" in readme
