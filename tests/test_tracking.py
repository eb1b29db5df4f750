"""Tracking: the learner's TensorBoard files hold the resolved config as text, the
hyperparameters and episode videos from the run's archive; W&B (``logging.wandb``) gets
metrics, config and H.264 videos, offline here; without the package, a clear error."""

from __future__ import annotations

import io
import logging
import os
import sys
from pathlib import Path

import pytest

from deploy.cli import main as gcrl
from learner.metrics import MetricsLog
from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, load_config


@pytest.fixture(scope="module")
def archived_run(tmp_path_factory) -> Path:
    """A run directory whose rollouts/ holds two finished expert episodes (32 px camera)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    run_dir = tmp_path_factory.mktemp("tracked") / "run"
    assert gcrl(["demo", "--archive", str(run_dir), "--episodes", "2", "--n-objects", "1", "--control",
                 "ee_delta", "--image-size", "32", "--max-steps", "60"]) == 0
    assert list((run_dir / "rollouts").glob("*.mcap"))
    return run_dir


def _config(*overrides: str) -> SystemConfig:
    return load_config(SystemConfig, None, ["run.id=tracked", "learner.learning_rate=0.001", "zenoh.user=u",
                                            "zenoh.password=hunter2", *overrides])


def _rows(log: MetricsLog, updates: range) -> None:
    for update in updates:
        log.log({"update": update, "env_steps": 100 * update, "recent_success_rate": 0.1 * update,
                 "recent_episode_return": -5.0 + update})
        if log.videos is not None:
            log.videos.wait(60)  # the test waits for each video; the learner does not


def test_tensorboard_gets_config_text_hparams_and_an_episode_video(archived_run, tmp_path):
    from PIL import Image
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from protocol.video import video_codec

    run_dir = tmp_path / "tb"
    run_dir.mkdir()
    (run_dir / "rollouts").symlink_to(archived_run / "rollouts")
    log = MetricsLog(run_dir, config=_config("logging.video_every_updates=2", "logging.video_max_frames=20"))
    _rows(log, range(1, 5))  # a video asked at update 2 and 4; each logged with the next row or at close
    assert log.videos is not None and log.videos.last_cost_s > 0
    cost = log.videos.last_cost_s
    log.close()

    events = EventAccumulator(str(run_dir / "tensorboard"), size_guidance={"images": 0, "tensors": 0}).Reload()
    assert {"recent_success_rate", "recent_episode_return"} <= set(events.Tags()["scalars"])
    text = events.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "[learner]" in text and "learning_rate = 0.001" in text and 'id = "tracked"' in text
    assert "hunter2" not in text and 'password = "(set)"' in text  # no secret in a tracker
    hparams = events.PluginTagToContent("hparams")
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(hparams)
    start = hparams["_hparams_/session_start_info"]
    assert b"learner.learning_rate" in start and b"env.image_size" in start and b"zenoh." not in start
    assert b"recent_success_rate" in hparams["_hparams_/experiment"]

    videos = events.Images("episode_video")
    assert [v.step for v in videos] == [200, 400]
    gif = Image.open(io.BytesIO(videos[0].encoded_image_string))
    assert gif.format == "GIF" and gif.n_frames == 20 and gif.size == (2 * 128 + 8, 128)  # camera | mask, 4x
    captions = events.Tensors("episode_video_caption/text_summary")
    assert b"goal" in captions[0].tensor_proto.string_val[0]
    assert video_codec(run_dir / "videos/update_000002.mp4") == ("h264", 20)
    print(f"episode video from the archive: {cost:.2f} s in its thread")


def test_no_archive_no_video_and_no_config_no_extras(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="learner.tracking")
    log = MetricsLog(tmp_path / "bare", config=_config("logging.video_every_updates=1"))
    _rows(log, range(1, 3))
    log.close()
    assert not (tmp_path / "bare/videos").exists()
    assert "no episode video" in caplog.text
    plain = MetricsLog(tmp_path / "plain", tensorboard=False)  # the SB3 baseline's use: CSV only
    assert plain.writer is None and plain.videos is None and plain.wandb is None
    plain.close()


def test_wandb_offline_gets_config_metrics_and_h264_videos(archived_run, tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    from protocol.video import video_codec

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_dir = tmp_path / "wb"
    run_dir.mkdir()
    (run_dir / "rollouts").symlink_to(archived_run / "rollouts")
    config = _config("logging.wandb=true", "logging.wandb_mode=offline", "logging.video_every_updates=2",
                     "logging.video_max_frames=10", "logging.tensorboard=false")
    log = MetricsLog(run_dir, config=config)
    assert log.writer is None and log.wandb is not None
    assert log.wandb.run.config["learner"]["learning_rate"] == 0.001
    assert log.wandb.run.config["zenoh"]["password"] == "(set)"
    _rows(log, range(1, 4))
    run_id = (run_dir / "wandb_run_id").read_text().strip()
    log.close()
    [offline] = list((run_dir / "wandb").glob("offline-run-*"))
    assert offline.name.endswith(run_id)
    records = next(offline.glob("run-*.wandb")).read_bytes()
    assert b"recent_success_rate" in records and b"env_steps" in records and b"hunter2" not in records
    [video] = list(offline.glob("files/media/videos/*.mp4"))
    assert video_codec(video) == ("h264", 10)

    again = MetricsLog(run_dir, config=config)  # a resumed learner: the same W&B run
    assert again.wandb.run.id == run_id
    again.close()


def test_wandb_without_the_package_is_a_clear_error(tmp_path, monkeypatch):
    from learner.tracking import import_wandb

    monkeypatch.setitem(sys.modules, "wandb", None)  # as if the extra were not installed
    with pytest.raises(ConfigError, match=r"pip install -e '\.\[wandb\]'"):
        import_wandb()
    with pytest.raises(ConfigError, match="logging.wandb = true"):
        MetricsLog(tmp_path, config=_config("logging.wandb=true"))
    assert _config().logging.wandb is False  # off by default
