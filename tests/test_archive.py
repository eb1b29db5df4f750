"""The MCAP rollout archive: what the actors write is what the stock mcap reader and ours read."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from deploy.cli import main as gcrl
from protocol.archive import RolloutWriter, iter_episodes, read_infos
from protocol.config import ArchiveConfig
from protocol.messages import EpisodeSummary, StepRecord

SIZE = 64
FOXGLOVE = {"foxglove.CompressedImage", "foxglove.RawImage", "foxglove.ImageAnnotations", "foxglove.Event"}


class JsonDecoderFactory(McapDecoderFactory):
    """The stock reader's hook for JSON channels (mcap ships the protobuf one separately)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def synthetic_obs(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Shaped like the env's observations: a smooth RGB frame, a 0/255 box mask, proprio."""
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    shift = int(rng.integers(0, 100))
    rgb = np.stack([x * 3 + shift, y * 3, (x + y + shift) % 256]).astype(np.uint8)
    mask = np.zeros((1, SIZE, SIZE), np.uint8)
    x0, y0 = rng.integers(0, SIZE - 10, size=2)
    mask[0, y0 : y0 + 10, x0 : x0 + 10] = 255
    return {"rgb": rgb, "goal_mask": mask, "proprio": rng.normal(size=15).astype(np.float32)}


def play_episode(writer: RolloutWriter, rng: np.random.Generator, env_id: int, episode: int, length: int,
                 success: bool, max_steps: int = 1000) -> dict:
    """One synthetic episode through the writer; returns what was written, for comparison."""
    obs = synthetic_obs(rng)
    written = {"actions": [], "rewards": [], "rgb": [obs["rgb"]], "mask": [obs["goal_mask"]]}
    for step in range(length):
        action = rng.uniform(-1, 1, size=7).astype(np.float32)
        reward = float(rng.normal())
        last = step == length - 1
        record = StepRecord(actor_id=0, env_id=env_id, episode=episode, step=step, action=action.tolist(),
                            reward=reward, terminated=last and success, truncated=last and not success,
                            proprio=obs["proprio"].tolist(), policy_version=episode, log_prob=-1.5, value=0.25,
                            mask_age=step % 3)
        writer.write_step(env_id, episode, step, obs, record, boxes=np.array([[80, 120, 400, 440]], np.float32),
                          box_labels=["apple"], frame_size=(800, 800), detector_latency_ms=4.0)
        written["actions"].append(action)
        written["rewards"].append(reward)
        obs = synthetic_obs(rng)
        written["rgb"].append(obs["rgb"])
        written["mask"].append(obs["goal_mask"])
    summary = EpisodeSummary(actor_id=0, env_id=env_id, episode=episode, seed=100 + episode, goal="apple",
                             prompt="apple", objects=["apple", "block"], n_objects=2,
                             episode_return=float(sum(written["rewards"])), length=length, success=success,
                             touched=success, terminated=success, policy_version_first=episode,
                             policy_version_last=episode)
    writer.end_episode(summary, final_obs=obs)
    return written


def write_archive(directory: Path, cfg: ArchiveConfig, episodes: int = 3, envs: int = 2, **kw) -> dict:
    rng = np.random.default_rng(0)
    expected = {}
    with RolloutWriter(directory, "test-run", 0, {"run": {"id": "test-run"}}, cfg, **kw) as writer:
        for episode in range(episodes):
            for env_id in range(envs):
                length = 5 + 3 * episode + env_id
                expected[(env_id, episode)] = play_episode(writer, rng, env_id, episode, length, env_id == 0)
    return expected


def stock_read(path: Path) -> tuple[dict, set[str], dict]:
    """Steps per (env, episode) and the schema names, read with the stock mcap reader only."""
    steps: dict[tuple[int, int], list[dict]] = {}
    log_times: dict[tuple[str, int], set[int]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None, f"{path} was not finished"
        schema_names = {s.name for s in summary.schemas.values()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            env = channel.topic.split("/")[2]
            log_times.setdefault((env, message.sequence), set())
            if channel.topic.endswith("/step"):
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                step = json.loads(message.data)
                steps.setdefault((step["env_id"], step["episode"]), []).append(step)
                log_times[(env, message.sequence)].add(message.log_time)
    return steps, schema_names, metadata


@pytest.mark.parametrize("encoding,image_schema", [("png", "foxglove.CompressedImage"),
                                                    ("raw", "foxglove.RawImage")])
def test_stock_reader_reads_every_step_and_schemas_are_foxglove(tmp_path, encoding, image_schema):
    expected = write_archive(tmp_path, ArchiveConfig(rotate_episodes=100, image_encoding=encoding))
    (path,) = sorted(tmp_path.glob("*.mcap"))
    steps, schema_names, metadata = stock_read(path)
    assert schema_names == {"gcrl.StepRecord", image_schema, "foxglove.ImageAnnotations", "foxglove.Event"}
    assert set(steps) == set(expected)
    for key, want in expected.items():
        got = steps[key]
        assert [s["step"] for s in got] == list(range(len(want["actions"])))
        np.testing.assert_array_equal(np.array([s["action"] for s in got], np.float32), np.array(want["actions"]))
        assert [s["reward"] for s in got] == want["rewards"]
    meta = metadata["gcrl.archive"]
    assert meta["run_id"] == "test-run" and json.loads(meta["resolved_config"]) == {"run": {"id": "test-run"}}
    assert {"project_version", "git_commit", "step_alignment"} <= set(meta)
    assert "T+1 observations" in meta["step_alignment"]


def test_each_step_keeps_its_own_boxes_and_labels_scaled_to_the_camera(tmp_path):
    rng = np.random.default_rng(3)
    boxes_per_step = [rng.uniform(0, 800, (n, 4)).astype(np.float32) for n in (1, 2, 0, 1, 2, 1)]
    labels_per_step = [["apple"], ["apple", "cup"], [], ["red cup"], ["apple"], ["apple"]]
    with RolloutWriter(tmp_path, "test-run", 0, {}, ArchiveConfig()) as writer:
        for step, (boxes, labels) in enumerate(zip(boxes_per_step, labels_per_step)):
            record = StepRecord(actor_id=0, env_id=0, episode=0, step=step, action=[0.0] * 7, reward=0.0,
                                terminated=False, truncated=False, proprio=[0.0] * 15, policy_version=0,
                                log_prob=0.0, value=0.0, mask_age=0, success=False, touched=False, distance=1.0)
            writer.write_step(0, 0, step, synthetic_obs(rng), record, boxes=boxes, box_labels=labels,
                              frame_size=(800, 800))
    (path,) = tmp_path.glob("*.mcap")
    scale = SIZE / 800
    with open(path, "rb") as f:
        messages = make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/actor0/env0/detections"])
        decoded = {message.sequence: annotations for _schema, _channel, message, annotations in messages}
    assert sorted(decoded) == list(range(len(boxes_per_step)))
    for step, (boxes, labels) in enumerate(zip(boxes_per_step, labels_per_step)):
        got = decoded[step]
        assert len(got.points) == len(boxes) and [t.text for t in got.texts] == labels[:len(boxes)]
        for outline, (x0, y0, x1, y1) in zip(got.points, boxes.astype(np.float64) * scale):
            corners = [(p.x, p.y) for p in outline.points]
            np.testing.assert_allclose(corners, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)], rtol=1e-6)


def test_messages_of_one_step_share_a_log_time_and_events_decode(tmp_path):
    write_archive(tmp_path, ArchiveConfig(), episodes=1, envs=1)
    (path,) = tmp_path.glob("*.mcap")
    by_seq: dict[int, set[int]] = {}
    events = []
    with open(path, "rb") as f:
        for _schema, channel, message, decoded in make_reader(
                f, decoder_factories=[DecoderFactory(), JsonDecoderFactory()]).iter_decoded_messages():
            if channel.topic.endswith("/episode"):
                events.append({kv.key: kv.value for kv in decoded.metadata})
            else:
                if channel.topic.endswith("/step"):
                    assert decoded["step"] == message.sequence
                by_seq.setdefault(message.sequence, set()).add(message.log_time)
    assert all(len(times) == 1 for times in by_seq.values())
    assert len(events) == 1 and events[0]["goal"] == "apple" and events[0]["success"] == "true"
    assert json.loads(events[0]["objects"]) == ["apple", "block"]


@pytest.mark.parametrize("encoding", ["png", "raw", "jpeg"])
def test_our_reader_gives_arrays_with_minari_alignment(tmp_path, encoding):
    expected = write_archive(tmp_path, ArchiveConfig(image_encoding=encoding), background=encoding == "png")
    episodes = {(e.info.env_id, e.info.episode): e for e in iter_episodes(tmp_path)}
    assert set(episodes) == set(expected)
    for key, want in expected.items():
        ep = episodes[key]
        T = len(want["actions"])
        assert ep.actions.shape == (T, 7) and ep.observations["rgb"].shape == (T + 1, 3, SIZE, SIZE)
        np.testing.assert_array_equal(ep.actions, np.array(want["actions"]))
        np.testing.assert_array_equal(ep.rewards, np.array(want["rewards"], np.float32))
        if encoding == "jpeg":  # lossy for the camera only
            assert np.abs(ep.observations["rgb"].astype(int) - np.stack(want["rgb"])).mean() < 8
        else:
            np.testing.assert_array_equal(ep.observations["rgb"], np.stack(want["rgb"]))
        np.testing.assert_array_equal(ep.observations["goal_mask"], np.stack(want["mask"]))
        assert ep.observations["proprio"].shape == (T + 1, 15)
        assert ep.terminated[-1] == (key[0] == 0) and ep.truncated[-1] == (key[0] != 0)
        assert not ep.terminated[:-1].any() and not ep.truncated[:-1].any()
        np.testing.assert_allclose(ep.boxes[0], [[80 * SIZE / 800, 120 * SIZE / 800, 400 * SIZE / 800,
                                                  440 * SIZE / 800]], rtol=1e-5)
        assert ep.summary.seed == 100 + key[1] and ep.info.mean_detector_latency_ms == 4.0


def test_rotation_by_episode_count_keeps_episodes_whole(tmp_path):
    expected = write_archive(tmp_path, ArchiveConfig(rotate_episodes=2), episodes=5, envs=1)
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 3
    counts = []
    for path in files:
        steps, _, _ = stock_read(path)  # every file finished
        counts.append(len(steps))
    assert counts == [2, 2, 1]
    assert sum(i.steps for i in read_infos(tmp_path)) == sum(len(e["actions"]) for e in expected.values())


def test_sampling_every_k_and_only_eval(tmp_path):
    write_archive(tmp_path / "k", ArchiveConfig(every_k_episodes=2), episodes=5, envs=1)
    assert [i.episode for i in read_infos(tmp_path / "k")] == [0, 2, 4]
    write_archive(tmp_path / "train", ArchiveConfig(only_eval=True), episodes=2, envs=1)
    assert not list((tmp_path / "train").glob("*.mcap"))
    write_archive(tmp_path / "eval", ArchiveConfig(only_eval=True), episodes=2, envs=1, evaluation=True)
    assert [i.episode for i in read_infos(tmp_path / "eval")] == [0, 1]


def _write_then_hang(directory: str, ready: str, complete: int) -> None:
    """Child process: write ``complete`` episodes, then a long unfinished one, then wait to be killed."""
    rng = np.random.default_rng(1)
    cfg = ArchiveConfig(chunk_kib=32, image_encoding="raw", compression="none")
    writer = RolloutWriter(directory, "crash-run", 0, {}, cfg)
    for episode in range(complete):
        play_episode(writer, rng, 0, episode, 10, True)
    obs = synthetic_obs(rng)
    for step in range(60):  # ~0.75 MB of raw frames: many chunks completed after the finished episodes
        record = StepRecord(actor_id=0, env_id=0, episode=complete, step=step, action=[0.0] * 7, reward=0.0,
                            terminated=False, truncated=False, proprio=[0.0] * 15, policy_version=0,
                            log_prob=0.0, value=0.0, mask_age=0)
        writer.write_step(0, complete, step, obs, record)
    writer.flush()
    Path(ready).touch()
    time.sleep(120)


def _sigkill_when_ready(proc, ready: Path, directory: Path) -> Path:
    """Start the writer process, SIGKILL it once it has touched ``ready``: -> its one archive file."""
    proc.start()
    deadline = time.monotonic() + 60
    while not ready.exists() and time.monotonic() < deadline and proc.is_alive():
        time.sleep(0.05)
    assert ready.exists(), "the writer process did not get ready"
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(10)
    (path,) = directory.glob("*.mcap")
    return path


def test_sigkilled_writer_keeps_completed_chunks_and_recover_makes_the_file_whole(tmp_path, capsys):
    ready = tmp_path / "ready"
    proc = mp.get_context("spawn").Process(target=_write_then_hang, args=(str(tmp_path / "r"), str(ready), 3))
    path = _sigkill_when_ready(proc, ready, tmp_path / "r")

    # The stock streaming reader yields every message of the completed chunks, then meets the cut.
    steps = 0
    with open(path, "rb") as f, pytest.raises(EndOfFile):
        for _, channel, _ in NonSeekingReader(f).iter_messages(log_time_order=False):
            steps += channel.topic.endswith("/step")
    assert steps >= 30 + 1
    infos = read_infos(path, include_incomplete=True)
    assert [(i.episode, i.steps, i.complete) for i in infos[:3]] == [(0, 10, True), (1, 10, True), (2, 10, True)]
    assert len(infos) == 4 and not infos[3].complete and infos[3].steps >= 1

    assert gcrl(["recover", str(path)]) == 0
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and sum(summary.statistics.channel_message_counts.values()) > 0
    recovered = read_infos(path, include_incomplete=True)
    assert [(i.episode, i.steps) for i in recovered] == [(i.episode, i.steps) for i in infos]
    assert (path.parent / (path.name + ".cutoff")).exists()
    again = tmp_path / "again.mcap"  # recovering a finished file changes nothing
    assert gcrl(["recover", str(path), "--out", str(again)]) == 0
    assert "already finished" in capsys.readouterr().out
    assert [(i.episode, i.steps) for i in read_infos(again, include_incomplete=True)] == \
        [(i.episode, i.steps) for i in infos]
    capsys.readouterr()
    assert gcrl(["inspect", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["episodes"] == 3 and report["episodes_cut_off"] == 1 and report["files_cut_off"] == 0


KILL_CHUNK_KIB = 1024  # larger than all the episodes together: only the episode ends finish chunks


def _end_episodes_then_hang(directory: str, ready: str, episodes: int, next_steps: int) -> None:
    """Child process: ``episodes`` whole episodes in 1 MiB chunks, a few steps of the next,
    then wait to be killed, as an actor killed right after an episode ended."""
    rng = np.random.default_rng(2)
    writer = RolloutWriter(directory, "kill-run", 0, {}, ArchiveConfig(chunk_kib=KILL_CHUNK_KIB))
    for episode in range(episodes):
        play_episode(writer, rng, 0, episode, 10, True)
    obs = synthetic_obs(rng)
    for step in range(next_steps):
        record = StepRecord(actor_id=0, env_id=0, episode=episodes, step=step, action=[0.0] * 7, reward=0.0,
                            terminated=False, truncated=False, proprio=[0.0] * 15, policy_version=0,
                            log_prob=0.0, value=0.0, mask_age=0)
        writer.write_step(0, episodes, step, obs, record)
    writer.flush()
    Path(ready).touch()
    time.sleep(120)


@pytest.mark.parametrize("next_steps", [0, 3])
def test_a_sigkilled_actor_loses_no_episode_that_ended(tmp_path, next_steps):
    """Each episode's end finishes its MCAP chunk, though all of them together are far
    smaller than a chunk: killed right after, or a few steps into the next, every ended
    episode is whole in the archive (before, all were in the one unfinished chunk)."""
    ready = tmp_path / "ready"
    proc = mp.get_context("spawn").Process(target=_end_episodes_then_hang,
                                           args=(str(tmp_path / "r"), str(ready), 2, next_steps))
    path = _sigkill_when_ready(proc, ready, tmp_path / "r")
    assert path.stat().st_size < KILL_CHUNK_KIB * 1024  # no chunk filled up on its own
    infos = read_infos(path, include_incomplete=True)
    assert [(i.episode, i.steps, i.complete) for i in infos[:2]] == [(0, 10, True), (1, 10, True)]
    assert len(infos) == 2  # the steps of the episode being played were in the unfinished chunk
    assert gcrl(["recover", str(path)]) == 0
    assert [(i.episode, i.complete) for i in read_infos(path)] == [(0, True), (1, True)]


def test_inspect_json_summary_and_filters(tmp_path, capsys):
    write_archive(tmp_path / "rollouts", ArchiveConfig(), episodes=2, envs=2)
    assert gcrl(["inspect", str(tmp_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 4 and out["success_rate"] == 0.5 and out["by_goal"]["apple"]["episodes"] == 4
    assert out["policy_version_min"] == 0 and out["policy_version_max"] == 1
    assert gcrl(["inspect", str(tmp_path), "--json", "--episodes", "--failure", "--policy-version", "1"]) == 0
    rows = json.loads(capsys.readouterr().out)["episodes_list"]
    assert [(r["env"], r["episode"], r["success"]) for r in rows] == [(1, 1, False)]
    assert gcrl(["inspect", str(tmp_path), "--episodes"]) == 0
    assert "by goal object" in capsys.readouterr().out


def test_export_writes_sheet_gif_and_video(tmp_path):
    write_archive(tmp_path, ArchiveConfig(), episodes=1, envs=1)
    for name in ("sheet.png", "ep.gif", "ep.mp4"):
        assert gcrl(["export", str(tmp_path), "--episode", "0", "--out", str(tmp_path / name)]) == 0
        assert (tmp_path / name).stat().st_size > 1000
    import cv2

    sheet = cv2.imread(str(tmp_path / "sheet.png"))
    assert sheet.shape[1] == 4 * (2 * 224 + 4 + 6)  # four frames a row, camera and mask side by side
    import av

    with av.open(str(tmp_path / "ep.mp4")) as video:  # H.264, which browsers play (not OpenCV's mp4v)
        stream = video.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.width == 2 * 224 + 4
        assert sum(1 for _ in video.decode(stream)) == len(next(iter_episodes(tmp_path)).observations["rgb"])
    assert gcrl(["export", str(tmp_path), "--episode", "7", "--out", str(tmp_path / "x.png")]) == 2


def _assert_clear_error(capsys, argv: list[str], words: str) -> None:
    assert gcrl(argv) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err, err


def test_chunks_written_without_crcs_read_back_the_same(tmp_path):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    crcs, episodes = {}, {}
    for name, cfg in (("with", ArchiveConfig()), ("without", ArchiveConfig(chunk_crc=False))):
        write_archive(tmp_path / name, cfg, episodes=2, envs=1)
        (path,) = (tmp_path / name).glob("*.mcap")
        with open(path, "rb") as f:
            crcs[name] = {r.uncompressed_crc for r in StreamReader(f, emit_chunks=True).records
                          if isinstance(r, Chunk)}
        episodes[name] = list(iter_episodes(tmp_path / name))
    assert 0 not in crcs["with"] and crcs["without"] == {0}
    assert len(episodes["with"]) == len(episodes["without"]) == 2
    for kept, plain in zip(episodes["with"], episodes["without"]):
        np.testing.assert_array_equal(kept.actions, plain.actions)
        for key in ("rgb", "goal_mask", "proprio"):
            np.testing.assert_array_equal(kept.observations[key], plain.observations[key])


def test_foreign_corrupt_and_missing_files_give_clear_errors(tmp_path, capsys):
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("other.Thing", "jsonschema", b"{}")
        channel = w.register_channel("/thing", "json", schema)
        w.add_message(channel, 1, b"{}", 1)
        w.finish()
    _assert_clear_error(capsys, ["inspect", str(foreign)], "not a gcrl rollout archive")

    write_archive(tmp_path / "good", ArchiveConfig(compression="none"), episodes=1, envs=1)
    (good,) = (tmp_path / "good").glob("*.mcap")
    data = bytearray(good.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = bytes(64)  # zero a stretch inside the first chunk
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(data))
    _assert_clear_error(capsys, ["inspect", str(corrupt)], "corrupt")
    salvaged = tmp_path / "salvaged.mcap"
    assert gcrl(["recover", str(corrupt), "--out", str(salvaged)]) == 0  # keeps what lies before the damage
    assert "damaged record" in capsys.readouterr().out and corrupt.exists()
    with open(salvaged, "rb") as f:
        assert make_reader(f).get_summary() is not None

    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    _assert_clear_error(capsys, ["inspect", str(junk)], "not an MCAP file")
    _assert_clear_error(capsys, ["inspect", str(tmp_path / "missing")], "no such file")
    _assert_clear_error(capsys, ["recover", str(junk)], "not")
    _assert_clear_error(capsys, ["export", str(foreign), "--episode", "0", "--out", str(tmp_path / "a.png")],
                        "not a gcrl rollout archive")


def test_real_env_rollout_reads_back_exactly(tmp_path):
    """A MuJoCo rollout, archived as an actor does, equals what the stock reader and ours return."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from actors.sim import ReachGraspEnv
    from protocol.config import EnvConfig

    env = ReachGraspEnv(EnvConfig(image_size=64, max_steps=12, n_objects=2))
    rng = np.random.default_rng(3)
    produced = {}
    with RolloutWriter(tmp_path, "env-run", 0, {}, ArchiveConfig()) as writer:
        for episode in range(2):
            obs, info = env.reset(seed=episode)
            frames, actions, rewards, ret = [obs["rgb"].copy()], [], [], 0.0
            for step in range(100):
                action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
                next_obs, reward, terminated, truncated, next_info = env.step(action)
                record = StepRecord(actor_id=0, env_id=0, episode=episode, step=step, action=action.tolist(),
                                    reward=float(reward), terminated=terminated, truncated=truncated,
                                    proprio=obs["proprio"].tolist(), policy_version=0, log_prob=0.0, value=0.0,
                                    mask_age=int(next_info["mask_age"]))
                box = info["goal_box"]
                writer.write_step(0, episode, step, obs, record, boxes=None if box is None else box[None],
                                  box_labels=[info["prompt"]], frame_size=(800, 800))
                actions.append(action)
                rewards.append(float(reward))
                ret += float(reward)
                obs, info = next_obs, next_info
                frames.append(obs["rgb"].copy())
                if terminated or truncated:
                    break
            writer.end_episode(EpisodeSummary(
                actor_id=0, env_id=0, episode=episode, seed=info["seed"], goal=info["goal"], prompt=info["prompt"],
                objects=list(info["objects"]), n_objects=info["n_objects"], episode_return=ret, length=step + 1,
                success=bool(info["success"]), touched=bool(info["touched"]), terminated=bool(terminated),
                policy_version_first=0, policy_version_last=0), final_obs=obs)
            produced[episode] = (np.array(actions), rewards, np.stack(frames), info["goal"])
    (path,) = tmp_path.glob("*.mcap")
    steps, _, _ = stock_read(path)
    for episode, (actions, rewards, _frames, _goal) in produced.items():
        got = steps[(0, episode)]
        assert len(got) == len(actions) and 1 <= len(actions) <= 12
        np.testing.assert_array_equal(np.array([s["action"] for s in got], np.float32), actions)
        assert [s["reward"] for s in got] == rewards
    for ep in iter_episodes(tmp_path):
        actions, rewards, frames, goal = produced[ep.info.episode]
        np.testing.assert_array_equal(ep.observations["rgb"], frames)
        assert ep.summary.goal == goal and (ep.truncated[-1] or ep.terminated[-1])


def test_rotation_with_interleaved_envs_never_splits_an_episode(tmp_path):
    rng = np.random.default_rng(5)
    lengths = {0: 3, 1: 7}
    written = {}
    with RolloutWriter(tmp_path, "rot", 0, {}, ArchiveConfig(rotate_episodes=1), background=True) as writer:
        episode, step = {0: 0, 1: 0}, {0: 0, 1: 0}
        for _ in range(21):
            for env_id in (0, 1):
                obs = synthetic_obs(rng)
                e, t = episode[env_id], step[env_id]
                last = t == lengths[env_id] - 1
                record = StepRecord(actor_id=0, env_id=env_id, episode=e, step=t, action=[float(t)] * 7,
                                    reward=float(e), terminated=False, truncated=last, proprio=[0.0] * 15,
                                    policy_version=0, log_prob=0.0, value=0.0, mask_age=0)
                writer.write_step(env_id, e, t, obs, record)
                step[env_id] += 1
                if last:
                    writer.end_episode(EpisodeSummary(
                        actor_id=0, env_id=env_id, episode=e, seed=e, goal="cup", prompt="cup", objects=["cup"],
                        n_objects=1, episode_return=float(e * lengths[env_id]), length=lengths[env_id],
                        success=False, touched=False, terminated=False, policy_version_first=0,
                        policy_version_last=0), final_obs=synthetic_obs(rng))
                    written[(env_id, e)] = lengths[env_id]
                    episode[env_id] += 1
                    step[env_id] = 0
    seen = {}
    for path in sorted(tmp_path.glob("*.mcap")):
        steps, _, _ = stock_read(path)  # every file finished, even those closed while the other env ran
        for key, records in steps.items():
            assert key not in seen, f"episode {key} split across files"
            seen[key] = len(records)
    assert {k: v for k, v in seen.items() if k in written} == written
    assert [(i.env_id, i.episode, i.steps) for i in read_infos(tmp_path) if i.env_id == 1] == \
        [(1, 0, 7), (1, 1, 7), (1, 2, 7)]
