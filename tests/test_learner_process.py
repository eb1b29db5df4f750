"""A real learner process on loopback Zenoh, fed real TrajectoryChunks by the test.

The test plays two actors: it asks for the first weights like a late actor, publishes
chunks, and watches weights versions, acks and stats go by; then it stops the learner
with SIGTERM, checks the checkpoint, resumes, and stops it with a Control message.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import threading
import time
import uuid
from collections import defaultdict

import numpy as np
import pytest
import torch
import zenoh

from deploy.live_view import _key_figures
from learner.checkpoint import load_checkpoint, load_policy
from learner.process import main as learner_main
from protocol import keys
from protocol.config import SystemConfig, ZenohConfig
from protocol.config_loading import load_config
from protocol.messages import (
    ChunkAck,
    Control,
    EpisodeSummary,
    PolicyWeights,
    Stats,
    TrajectoryChunk,
)
from protocol.metric_names import PPO
from protocol.session import free_port, open_session
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import episode_summary, make_chunk
from testkit.poll import wait_until

pytestmark = pytest.mark.timeout(300)


class FakeActors:
    """The test's Zenoh session: publishes chunks, records weights, acks and stats."""

    def __init__(self, config: SystemConfig, port: int) -> None:
        self.config, self.run = config, config.run.id
        self.session = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], gossip_scouting=False))
        self.versions: list[int] = []
        self.acks: dict[int, list[ChunkAck]] = defaultdict(list)
        self.stats: list[Stats] = []
        self.lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber(keys.weights(self.run), self._on_weights),
            self.session.declare_subscriber(keys.chunk_acks(self.run), self._on_ack),
            self.session.declare_subscriber(keys.stats(self.run, "learner", "learner"), self._on_stats),
        ]
        self.shapes = observation_shapes(config.env)
        self.action_dim = action_dim(config.env)
        self.rng = np.random.default_rng(0)
        self.sent = defaultdict(int)

    def _on_weights(self, sample) -> None:
        with self.lock:
            self.versions.append(PolicyWeights.decode(sample.payload.to_bytes()).version)

    def _on_ack(self, sample) -> None:
        ack = ChunkAck.decode(sample.payload.to_bytes())
        with self.lock:
            self.acks[ack.actor_id].append(ack)

    def _on_stats(self, sample) -> None:
        with self.lock:
            self.stats.append(Stats.decode(sample.payload.to_bytes()))

    def latest_version(self) -> int | None:
        """What a late actor does: query the learner's newest weights."""
        for reply in self.session.get(keys.latest_weights(self.run), timeout=2.0):
            if reply.ok is not None:
                return PolicyWeights.decode(reply.ok.payload.to_bytes()).version
        return None

    def send_chunk(self, actor_id: int, version: int, steps: int = 32, image_size: int | None = None) -> None:
        chunk = self.make_chunk(actor_id, version, steps, image_size)
        # BLOCK, as real actors send chunks: under DROP (Zenoh's default) a loaded machine may
        # drop the put, and the learner then never sees the chunk the test waits on.
        self.session.put(keys.trajectories(self.run, actor_id), chunk.encode(),
                         congestion_control=zenoh.CongestionControl.BLOCK)
        self.sent[actor_id] += 1

    def make_chunk(self, actor_id: int, version: int, steps: int = 32,
                   image_size: int | None = None) -> TrajectoryChunk:
        shapes = {k: (s[0], image_size, image_size) if image_size and len(s) == 3 else s  # another config's
                  for k, s in self.shapes.items()}
        truncated = np.zeros(steps, bool)
        truncated[steps // 2] = True
        return make_chunk(
            steps, self.action_dim, shapes, self.rng, version, run_id=self.run, actor_id=actor_id,
            chunk_index=self.sent[actor_id], log_probs=np.full(steps, -4.0, np.float32),
            rewards=self.rng.standard_normal(steps).astype(np.float32), truncated=truncated,
            mask_age=np.ones(steps, np.int32), truncation_values=truncated.astype(np.float32), next_value=0.5,
            episodes=[self.episode(actor_id)],
        )

    def episode(self, actor_id: int) -> EpisodeSummary:
        """Every chunk ends an episode: actor 0 always grasps the apple, actor 1 misses the block."""
        goal, success = ("apple", True) if actor_id == 0 else ("block", False)
        return episode_summary(actor_id, goal, success, episode=self.sent[actor_id], episode_return=10.0 if success else -5.0,
                               length=16)

    def newest_version(self) -> int:
        with self.lock:
            return max(self.versions, default=-1)

    def last_status(self) -> str:
        with self.lock:
            return self.stats[-1].status if self.stats else ""

    def last_figures(self) -> dict[str, float]:
        with self.lock:
            return dict(self.stats[-1].figures) if self.stats else {}

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.session.close()


def train_one_update(actors: FakeActors, version: int) -> int:
    """Two actors send a chunk each under ``version`` (64 steps: one update) -> new version."""
    for actor_id in (0, 1):
        actors.send_chunk(actor_id, version)
    wait_until(lambda: actors.newest_version() > version, 60, f"weights after version {version}")
    return actors.newest_version()


def test_learner_process_trains_acks_drops_rejects_checkpoints_and_resumes(tmp_path):
    port = free_port()
    run_id = f"learner-test-{uuid.uuid4().hex[:8]}"
    config = load_config(SystemConfig, overrides=[
        f"run.id='{run_id}'", f"run.dir='{tmp_path / 'run'}'", "run.total_steps=100000",
        "env.image_size=36", "env.control='ee_delta'",
        "learner.steps_per_update=64", "learner.minibatch_size=32", "learner.epochs=1",
        "learner.hidden=32", "learner.max_policy_lag=1", "learner.stats_interval_s=0.3",
        "learner.waiting_log_s=1", "learner.torch_threads=1",
        f"zenoh.connect=['tcp/127.0.0.1:{port}']", "zenoh.gossip_scouting=false",
    ])
    spawn = multiprocessing.get_context("spawn")
    actors = FakeActors(config, port)
    learner = spawn.Process(target=learner_main, args=(config,), daemon=True)
    learner.start()
    try:
        wait_until(lambda: actors.latest_version() == 0, 60, "version 0 from the latest-weights queryable")
        # No actor yet: the learner says it is waiting rather than hanging silently.
        wait_until(lambda: actors.last_status().startswith("waiting for actors ("), 30, "a 'waiting' status")
        version = 0
        for _ in range(2):
            version = train_one_update(actors, version)
        assert version == 2
        wait_until(lambda: len(actors.acks[0]) >= 2 and len(actors.acks[1]) >= 2, 30, "acks")
        # Acks repeat every ACK_REPEAT_S (they say where things stand): the counts as they changed.
        counts = [a.chunks_received for a in actors.acks[0]]
        assert [n for i, n in enumerate(counts) if i == 0 or n != counts[i - 1]][:2] == [1, 2], counts
        assert actors.acks[1][-1].policy_version >= 1

        # Garbage on the trajectory key is rejected and counted; the learner carries on.
        actors.session.put(keys.trajectories(run_id, 0), b"not a chunk at all")
        # A chunk of another image size (an actor on another config) is rejected too.
        actors.send_chunk(0, version, image_size=40)
        # A chunk from version 0 is 2 versions behind: past max_policy_lag = 1, dropped.
        actors.send_chunk(1, version=0)
        version = train_one_update(actors, version)
        assert version == 3
        wait_until(lambda: actors.last_figures().get("version") == 3, 30, "stats after update 3")
        figures = actors.last_figures()
        assert figures["chunks_rejected/malformed"] == 1 and figures["chunks_rejected/wrong_shape"] == 1
        assert figures["samples_dropped_stale"] == 32
        assert figures["chunks_dropped/actor1"] == 1
        assert figures["chunks_received/actor0"] == 3 and figures["chunks_received/actor1"] == 4
        assert figures["chunks_used"] == 6 and figures["env_steps"] == 3 * 64
        # Episodes of used chunks (the stale chunk's too: it ended an episode all the same).
        assert figures["recent_episodes"] == 7 and figures["recent_success_rate"] == pytest.approx(3 / 7)
        assert figures["recent_success_rate/apple"] == 1.0 and figures["recent_success_rate/block"] == 0.0
        asked: set[str] = set()

        class Recorder(dict):  # the live view reads only what the learner emits
            def get(self, key, default=None):
                asked.add(key)
                return super().get(key, default)

        _key_figures("learner", Recorder(figures))
        assert asked <= set(figures), sorted(asked - set(figures))
        assert learner.is_alive()
        with actors.lock:
            assert actors.versions == sorted(actors.versions) and actors.versions[-1] == 3

        learner.terminate()  # SIGTERM
        learner.join(90)
        assert learner.exitcode == 0
        run_dir = tmp_path / "run"
        checkpoint = load_checkpoint(run_dir)
        assert checkpoint["progress"]["version"] == 3 and checkpoint["progress"]["env_steps"] == 192
        assert checkpoint["config"]["run"]["id"] == run_id
        policy, _ = load_policy(run_dir / "checkpoints" / "latest.pt")
        assert policy.architecture["hidden"] == 32
        assert (run_dir / "learning_curves.png").stat().st_size > 10_000
        rows = (run_dir / "metrics.csv").read_text().splitlines()
        assert len(rows) == 1 + 3 and rows[0].startswith("update,version,env_steps,")
        for column in ("lag_mean", PPO.EXPLAINED_VARIANCE, PPO.APPROX_KL, "success_rate/apple", "mask_age_mean"):
            assert column in rows[0].split(","), column
        assert list((run_dir / "tensorboard").glob("events.out.tfevents.*"))

        # --resume: the version count goes on from the checkpoint.
        learner = spawn.Process(target=learner_main, args=(config,), kwargs={"resume": True}, daemon=True)
        learner.start()
        wait_until(lambda: actors.latest_version() == 3, 60, "the resumed learner's version 3")
        assert train_one_update(actors, 3) == 4
        actors.session.put(keys.control(run_id), Control(command="stop", reason="test").encode())
        learner.join(90)
        assert learner.exitcode == 0
        resumed = load_checkpoint(run_dir)["progress"]
        assert resumed["version"] == 4
        # The clock goes on too: time_budget_s counts over launches, curves do not restart at 0.
        assert resumed["wall_s"] > checkpoint["progress"]["wall_s"] > 0
        rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
        assert len(rows) == 4 and float(rows[3]["wall_s"]) > float(rows[2]["wall_s"])
    finally:
        if learner.is_alive():
            learner.kill()
        actors.close()
    json.dumps(figures)  # stats figures are plain numbers


def test_gcrl_learner_command_takes_a_config_overrides_and_resume(tmp_path):
    from deploy.cli import build_parser
    from protocol.config_loading import config_from_args

    config_file = tmp_path / "tiny.toml"
    config_file.write_text("[learner]\nsteps_per_update = 64\nminibatch_size = 32\n")
    args = build_parser(only="learner").parse_args(
        ["learner", str(config_file), "--set", "learner.epochs=1", "--resume"])
    config = config_from_args(SystemConfig, args)
    assert args.resume and config.learner.steps_per_update == 64 and config.learner.epochs == 1


def test_an_actor_catches_up_on_weights_its_subscription_missed():
    """Weights go out best-effort (a dead link must not stall the others); asking recovers a lost one,
    as soon as an ack names the missing version, or at the latest every weights_check_s."""
    from actors.learner_link import LearnerLink
    from learner.exchange import WeightsServer
    from protocol.policy import build_policy

    port = free_port()
    run_id = f"catchup-{uuid.uuid4().hex[:8]}"
    config = load_config(SystemConfig, overrides=["env.image_size=36", "learner.hidden=16"])
    learner_policy, actor_policy = (build_policy(observation_shapes(config.env), action_dim(config.env),
                                                 config.learner) for _ in range(2))
    learner_session = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], gossip_scouting=False))
    actor_session = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"], gossip_scouting=False))
    server = WeightsServer(learner_session, run_id, learner_id="L1")
    bad: list[str] = []
    link = LearnerLink(actor_session, run_id, 0, "actor0", actor_policy, bad.append, check_every_s=600.0)
    real_publisher = server.publisher

    class LostOnTheWay:  # what a congested link does to a best-effort publication
        def put(self, payload: bytes) -> None:
            pass

        def undeclare(self) -> None:
            real_publisher.undeclare()

    def publish_lost(version: int) -> None:
        with torch.no_grad():
            for parameter in learner_policy.parameters():
                parameter.fill_(float(version))
        server.publisher = LostOnTheWay()
        server.publish(learner_policy, version)

    try:
        server.publish(learner_policy, 0)
        assert link.fetch_initial_weights(threading.Event(), lambda s: None, timeout_s=20), bad
        # An asker that holds the newest version gets no answer (a few bytes, not the weights).
        current = list(actor_session.get(keys.newer_weights(run_id, "L1", 0), timeout=3.0))
        assert [r for r in current if r.ok is not None] == []
        # Version 1 never reaches the actor; the next ack names it, so the actor asks.
        publish_lost(1)
        time.sleep(1.5)
        assert not link.swap_weights() and link.version == 0, "asked before any sign of a newer version"
        ack = ChunkAck(actor_id=0, chunks_received=0, policy_version=1, learner_id="L1")
        learner_session.put(keys.chunk_acks(run_id, 0), ack.encode())
        started = time.monotonic()
        wait_until(lambda: link.swap_weights() or link.version == 1, 10, "the actor to ask for version 1")
        assert time.monotonic() - started < 5.0
        assert link.weights_caught_up == 1 and all(bool((p == 1.0).all()) for p in actor_policy.parameters())
        # No ack at all: the periodic ask finds version 2.
        link.weights.check_every_s = 0.5
        publish_lost(2)
        wait_until(lambda: link.swap_weights() or link.version == 2, 10, "the periodic ask to find version 2")
        assert link.figures()["weights_caught_up"] == 2.0 and not bad
    finally:
        link.close()
        server.close()
        actor_session.close()
        learner_session.close()


def test_a_learner_killed_between_its_two_checkpoint_files_resumes_from_the_numbered_one(tmp_path):
    """SIGKILL after ckpt_<version>.pt but before latest.pt leaves latest.tmp; resuming must work."""
    from learner.checkpoint import save_checkpoint
    from protocol.policy import build_policy

    config = load_config(SystemConfig, overrides=["env.image_size=36", "learner.hidden=16"])
    policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner)
    optimizer = torch.optim.Adam(policy.parameters())
    for version in (3, 4):
        save_checkpoint(tmp_path, policy, optimizer, {"version": version, "updates": version, "env_steps": 64},
                        {"run": {}})
    (tmp_path / "checkpoints" / "latest.pt").unlink()
    (tmp_path / "checkpoints" / "latest.tmp").write_bytes(b"")  # the half-written one
    assert load_checkpoint(tmp_path)["progress"]["version"] == 4
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "elsewhere")


def test_chunks_in_a_sigkilled_learners_batch_are_resent_and_trained_on_by_the_restarted_one(tmp_path):
    """Acknowledged is not yet safe: the actor holds its chunks until the learner says they
    are trained on, and resends them to a restarted learner, which trains on them."""
    from actors.learner_link import LearnerLink
    from protocol.policy import build_policy

    port = free_port()
    run_id = f"resend-{uuid.uuid4().hex[:8]}"
    config = load_config(SystemConfig, overrides=[
        f"run.id='{run_id}'", f"run.dir='{tmp_path / 'run'}'", "run.total_steps=100000",
        "env.image_size=36", "env.control='ee_delta'", "learner.steps_per_update=64",
        "learner.minibatch_size=32", "learner.epochs=1", "learner.hidden=32", "learner.stats_interval_s=0.2",
        "learner.checkpoint_interval_s=0.5", "learner.torch_threads=1",
        f"zenoh.connect=['tcp/127.0.0.1:{port}']", "zenoh.gossip_scouting=false",
    ])
    spawn = multiprocessing.get_context("spawn")
    actors = FakeActors(config, port)
    policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner)
    bad: list[str] = []
    link = LearnerLink(actors.session, run_id, 0, "actor0", policy, bad.append, check_every_s=0.0, max_held=16)

    def send() -> None:
        link.send(actors.make_chunk(0, link.version))
        actors.sent[0] += 1

    def learner_figure(name: str) -> float:
        return actors.last_figures().get(name, -1.0)

    def saved_version() -> int:
        try:
            return int(load_checkpoint(tmp_path / "run")["progress"]["version"])
        except FileNotFoundError:
            return -1

    learner = spawn.Process(target=learner_main, args=(config,), daemon=True)
    learner.start()
    try:
        assert link.fetch_initial_weights(threading.Event(), lambda s: None, timeout_s=60)
        send()
        send()  # 64 steps: one update, after which both are done and forgotten
        wait_until(lambda: link.swap_weights() or (link.version == 1 and link.figures()["chunks_held"] == 0),
                   60, "the update and its done-ack")
        wait_until(lambda: saved_version() == 1, 30, "a checkpoint of v1")
        send()  # half a batch: taken in (and acknowledged as received), not trained on
        wait_until(lambda: learner_figure("chunks_waiting") == 1 and link.unacknowledged() == 0, 30,
                   "the third chunk to wait in the batch, its receipt acknowledged")
        assert link.figures()["chunks_held"] == 1
        learner.kill()  # SIGKILL: the batch dies with it
        learner.join(30)

        learner = spawn.Process(target=learner_main, args=(config,), kwargs={"resume_if_present": True},
                                daemon=True)
        learner.start()
        wait_until(lambda: link.swap_weights() and link.learner_restarts == 1, 90, "the restarted learner's weights")
        assert link.figures()["chunks_resent"] == 1
        send()  # with the resent one: a whole batch again
        wait_until(lambda: learner_figure("version") == 2, 60, "the restarted learner's update")
        wait_until(lambda: learner_figure("chunks_used") == 2, 30, "stats of the update")
        assert learner_figure("chunks_resent") == 1 and learner_figure("chunks_duplicate") == 0
        assert learner_figure("chunks_received") == 2
        wait_until(lambda: (link.unacknowledged(), link.figures()["chunks_held"]) == (0, 0), 30,
                   "the done-ack of the resent chunk and the new one")
        assert link.chunks_written_off == 0 and not bad
        actors.session.put(keys.control(run_id), Control(command="stop", reason="test").encode())
        learner.join(90)
        assert learner.exitcode == 0
        final = load_checkpoint(tmp_path / "run")
        assert final["progress"]["env_steps"] == 128
        assert final["chunks_done"] == {"0": {"sender": link.sender_id, "through": 3}}
    finally:
        if learner.is_alive():
            learner.kill()
        link.close()
        actors.close()
