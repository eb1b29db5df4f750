"""A mask request that brings no mask is an outcome to count, never a crash (issue 17).

Every kind of ``protocol.messages.REFUSAL_KINDS`` is produced for real: the service's own
refusals by the real service (the ``refusing`` fault-injection backend, a tiny
``detector.deadline_ms``, a garbage query), the client's by a detector that never answers,
no detector at all, or a queryable whose reply does not decode. Zenoh runs on loopback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from actors.masks.client import MaskClient
from actors.masks.exchange import MaskExchange
from actors.rollout import EpisodeTracker
from detector_service.backends import build_backend
from detector_service.service import DetectorService
from protocol import keys
from protocol.archive import format as fmt
from protocol.archive.reader import iter_episodes, read_infos
from protocol.archive.writer import RolloutWriter
from protocol.config import SystemConfig, ZenohConfig
from protocol.config_loading import load_config
from protocol.messages import REFUSAL_KINDS, Control, EpisodeSummary, StepRecord
from protocol.session import free_port, open_session
from testkit.launching import ROOT, TINY, Run, finish, launch, read_processes

# --- one request per kind, through the real client and the real service -------------------

SIZE = 24


def _config(*overrides: str) -> SystemConfig:
    return load_config(SystemConfig, None, ["env.goal_mode='mask'", f"env.image_size={SIZE}", "run.id='refusals'",
                                            "actors.mask_timeout_s=0.5", *overrides])


def _obs_info() -> tuple[dict, dict]:
    obs = {"rgb": np.full((3, SIZE, SIZE), 90, np.uint8)}
    info = {"gt_boxes": np.array([[100, 100, 400, 400]], np.float32), "gt_labels": ["apple"], "prompt": "apple",
            "n_objects": 1}
    return obs, info


class _Net:
    """A listening session (the detector's side) and a connected one (the actor's)."""

    def __init__(self) -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.server = open_session(ZenohConfig(), listen=[endpoint], connect=[])
        self.client = open_session(ZenohConfig(), listen=[], connect=[endpoint])

    def close(self) -> None:
        self.client.close()
        self.server.close()


def _exchange(net: _Net, config: SystemConfig) -> MaskExchange:
    client = MaskClient(net.client, config.run.id, config.actors.mask_timeout_s)
    exchange = MaskExchange(client, config, actor_id=0, n_envs=1)
    # A mask from an earlier reply, to see what 'last' and 'empty' leave the policy.
    exchange.envs[0].mask[:] = 1
    return exchange


def _ask_once(exchange: MaskExchange) -> EpisodeTracker:
    tracker = EpisodeTracker(seed=0, goal="apple", prompt="apple", objects=["apple"])
    obs, info = _obs_info()
    exchange.send(0, None, obs, info, episode=0, step=3)
    exchange.wait(0, tracker)
    return tracker


def _garbage_request_reply(net: _Net) -> bytes:
    """What the real service answers to a query that is no MaskRequest."""
    replies = list(net.client.get(keys.mask_requests("refusals"), payload=b"not a mask request", timeout=5.0))
    assert replies and replies[0].ok is not None
    return replies[0].ok.payload.to_bytes()


KINDS = ["bad_request", "deadline", "overloaded", "backend", "shutdown", "timeout", "no_service", "bad_reply"]
assert set(KINDS) <= set(REFUSAL_KINDS)


def _serve(net: _Net, kind: str, on_error: str) -> tuple[SystemConfig, list]:
    """Start what answers ``kind`` on the server session; return the config and what to close."""
    closers: list = []
    if kind == "deadline":
        config = _config(f"actors.on_mask_error='{on_error}'", "detector.deadline_ms=0.001",
                         "detector.max_wait_ms=50")
    elif kind in ("overloaded", "backend", "shutdown", "timeout"):
        refuse = "never_answer" if kind == "timeout" else kind
        config = _config(f"actors.on_mask_error='{on_error}'", "detector.backend='refusing'",
                         f"detector.refuse_kind='{refuse}'")
    else:
        config = _config(f"actors.on_mask_error='{on_error}'", "detector.backend='refusing'")
    if kind in ("deadline", "overloaded", "backend", "shutdown", "timeout", "bad_request"):
        backend = build_backend(config.detector)
        service = DetectorService(net.server, config, backend)
        service.start()
        closers += [backend.close, service.stop]  # backend first: frees a held 'never_answer' batch
    if kind == "bad_request":
        time.sleep(0.5)  # the queryable must be known to the client session before the raw get
        reply = _garbage_request_reply(net)
        for close in closers:
            close()
        closers = []
        # Replay the service's own bad_request answer to the actor's real request.
        queryable = net.server.declare_queryable(keys.mask_requests(config.run.id),
                                                 lambda q: (q.reply(q.key_expr, reply), q.drop()))
        closers.append(queryable.undeclare)
    elif kind == "bad_reply":
        queryable = net.server.declare_queryable(keys.mask_requests(config.run.id),
                                                 lambda q: (q.reply(q.key_expr, b"\x00garbage"), q.drop()))
        closers.append(queryable.undeclare)
    if kind != "no_service":
        time.sleep(0.5)  # let the client session learn of the queryable
    return config, closers


@pytest.mark.parametrize("on_error", ["last", "empty"])
@pytest.mark.parametrize("kind", KINDS)
def test_each_refusal_kind_is_counted_once_and_leaves_the_configured_mask(kind: str, on_error: str) -> None:
    net = _Net()
    closers: list = []
    try:
        config, closers = _serve(net, kind, on_error)
        exchange = _exchange(net, config)
        tracker = _ask_once(exchange)
        state = exchange.envs[0]
        figures = exchange.figures()
        assert state.pending is None
        assert figures["mask_errors"] == 1 and figures[f"mask_error/{kind}"] == 1, figures
        assert figures["mask_replies"] == 0
        assert figures["mask_timeouts"] == (1 if kind == "timeout" else 0)
        assert tracker.mask_timeouts == 1  # the episode's count of requests without a mask
        refusals = state.take_refusals()
        assert [k for k, _ in refusals] == [kind] and refusals[0][1]
        assert state.take_refusals() == []
        if on_error == "last":
            assert state.mask.all() and state.mask_step == 0
        else:
            assert not state.mask.any() and state.mask_step == 3 and len(state.boxes) == 0
    finally:
        for close in reversed(closers):
            close()
        net.close()


def test_a_refusal_never_carries_boxes_and_names_its_request() -> None:
    # The service's bad_request answer has request and env id -1 (it could not read them);
    # the client gives it the ids of the get it answers, and drops any boxes it carries.
    net = _Net()
    closers: list = []
    try:
        config, closers = _serve(net, "bad_request", "last")
        client = MaskClient(net.client, config.run.id, 1.0)
        from protocol.messages import MaskRequest

        obs, info = _obs_info()
        client.request(7, MaskRequest(run_id=config.run.id, actor_id=2, env_id=7, request_id=41, prompt="apple",
                                      frame=obs["rgb"].transpose(1, 2, 0).copy()))
        reply = None
        for _ in range(100):
            got = client.poll()
            if got:
                (env_id, reply), = got
                break
            time.sleep(0.02)
        assert reply is not None and env_id == 7
        assert not reply.ok and reply.error_kind == "bad_request" and "malformed" in reply.error
        assert (reply.request_id, reply.env_id, reply.actor_id) == (41, 7, 2)
        assert len(reply.chosen_boxes()) == 0
    finally:
        for close in reversed(closers):
            close()
        net.close()


# --- the archive ----------------------------------------------------------------------------

def test_archive_records_refusals_and_never_divides_by_an_empty_frame(tmp_path: Path) -> None:
    obs = {"rgb": np.zeros((3, SIZE, SIZE), np.uint8), "goal_mask": np.zeros((1, SIZE, SIZE), np.uint8),
           "proprio": np.zeros(4, np.float32)}
    writer = RolloutWriter(tmp_path, "r", 0, {}, None)
    for step in range(3):
        record = StepRecord(actor_id=0, env_id=0, episode=0, step=step, action=[0.0], reward=-1.0, terminated=False,
                            truncated=step == 2, proprio=[0.0] * 4, policy_version=0, log_prob=0.0, value=0.0,
                            mask_age=step, success=False, touched=False, distance=0.3)
        # No mask has come yet: no boxes and the (0, 0) frame size a refusal leaves behind.
        refusals = [("deadline", "waited 3 ms")] if step != 1 else [("timeout", "no answer"), ("no_service", "none")]
        writer.write_step(0, 0, step, obs, record, boxes=np.zeros((0, 4), np.float32), box_labels=[],
                          frame_size=(0, 0), detector_latency_ms=0.0, refusals=refusals)
    writer.end_episode(EpisodeSummary(actor_id=0, env_id=0, episode=0, seed=1, goal="apple", prompt="apple",
                                      objects=["apple"], n_objects=1, episode_return=-3.0, length=3, success=False,
                                      touched=False, terminated=False, policy_version_first=0,
                                      policy_version_last=0, mask_timeouts=4), obs)
    writer.close()
    (episode,) = list(iter_episodes(tmp_path))
    assert episode.mask_refusals == [["deadline"], ["timeout", "no_service"], ["deadline"]]
    assert all(len(b) == 0 for b in episode.boxes)
    (info,) = read_infos(tmp_path)
    assert info.mask_refusals == {"deadline": 2, "timeout": 1, "no_service": 1}
    # The stock reader alone decodes the refusal events.
    with open(next(tmp_path.glob("*.mcap")), "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        events = [(m.sequence, {kv.key: kv.value for kv in decoded.metadata}) for _, _, m, decoded
                  in reader.iter_decoded_messages(topics=[fmt.topic(0, 0, fmt.REFUSAL_TOPIC)])]
    assert [(seq, e["kind"], e["step"]) for seq, e in events] == [
        (0, "deadline", "0"), (1, "timeout", "1"), (1, "no_service", "1"), (2, "deadline", "2")]


def test_box_scale_treats_empty_sizes_as_the_camera_pixels() -> None:
    assert fmt.box_scale((64, 64), (0, 0)) == (1.0, 1.0)
    assert fmt.box_scale((64, 64), None) == (1.0, 1.0)
    assert fmt.box_scale(None, (0, 0)) == (1.0, 1.0)
    assert fmt.box_scale((64, 32), (128, 128)) == (0.25, 0.5)


# --- whole runs ------------------------------------------------------------------------------

ENVS_PER_ACTOR = 1  # as testkit.launching.TINY: one request in flight when the run stops
RUN = [f"actors.envs_per_actor={ENVS_PER_ACTOR}", "actors.count=1", "env.max_steps=30", "run.total_steps=64",
       "learner.steps_per_update=64", "learner.minibatch_size=64", "actors.chunk_steps=32",
       "actors.mask_timeout_s=0.5", "run.time_budget_s=0"]
LAUNCH_KINDS = {
    "deadline": ["detector.deadline_ms=0.01"],
    "backend": ["detector.backend='refusing'", "detector.refuse_kind='backend'"],
    "overloaded": ["detector.backend='refusing'", "detector.refuse_kind='overloaded'"],
    "bad_request": ["detector.backend='refusing'", "detector.refuse_kind='bad_request'"],
    "shutdown": ["detector.backend='refusing'", "detector.refuse_kind='shutdown'"],
    # The held batch stops the service's worker: the queue must outlast the run's requests.
    "timeout": ["detector.backend='refusing'", "detector.refuse_kind='never_answer'", "detector.queue_size=100000"],
}


STOP_KINDS = {"shutdown", "no_service"}  # what the run's own stop may add, once per env in flight


def _check_archive(run_dir: Path, kind: str, stop_refusals: int = 0) -> None:
    """Every refusal archived is the injected kind, but for at most `stop_refusals` of the stop's."""
    infos = read_infos(run_dir)
    assert infos, "no episode archived"
    refused = sum(i.mask_refusals.get(kind, 0) for i in infos)
    assert refused > 0, [i.mask_refusals for i in infos]
    events: Counter[str] = Counter()
    for file in sorted((run_dir / "rollouts").glob("*.mcap")):
        with open(file, "rb") as f:  # finished files: the stock seeking reader opens them
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            assert reader.get_summary() is not None
            topics = [c.topic for c in reader.get_summary().channels.values()
                      if c.topic.endswith("/" + fmt.REFUSAL_TOPIC)]
            events.update({kv.key: kv.value for kv in event.metadata}["kind"]
                          for _, _, _, event in reader.iter_decoded_messages(topics=topics))
    # The stop's refusal lands on the step in flight: in the raw events, and in an episode's
    # summary only if that step ended one.
    for counts in [events] + [Counter(i.mask_refusals) for i in infos]:
        others = {k: v for k, v in counts.items() if k != kind}
        assert set(others) <= STOP_KINDS and sum(others.values()) <= stop_refusals, (kind, dict(events))
    assert events[kind] >= refused, (dict(events), refused)


@pytest.mark.parametrize("kind", list(LAUNCH_KINDS))
def test_a_launch_whose_detector_only_refuses_runs_to_its_budget(tmp_path: Path, kind: str) -> None:
    run_id = f"refuse-{kind.replace('_', '-')}"
    run = Run(tmp_path, run_id, RUN + LAUNCH_KINDS[kind])  # watches the actor's stats on the hub
    try:
        out = finish(run.proc, 240)  # the run ends by itself, at its step budget
        # The actor's last stats ('stopped') left before it exited, so before the hub closed.
        figures = dict(run.monitor.stats[("actor", "actor0")].figures)
    finally:
        run.monitor.close()
        run.session.close()
    assert run.proc.returncode == 0, out[-3000:]
    assert "learner reached its step budget" in out, out[-3000:]
    table = read_processes(tmp_path / run_id)["processes"]
    actor = next(p for p in table if p["name"] == "actor0")
    assert actor["restarts"] == 0 and all(code == 0 for code in actor["exit_codes"]), (table, out[-3000:])
    assert figures.get(f"mask_error/{kind}", 0) > 0 and figures["mask_replies"] == 0, figures
    # Every refusal counted once by kind. Besides the one injected, only the run's own stop may
    # refuse: the request each env has in flight when the detector stops first.
    others = {k: v for k, v in figures.items() if k.startswith("mask_error/") and k != f"mask_error/{kind}"}
    assert set(others) <= {"mask_error/shutdown", "mask_error/no_service"}, figures
    assert sum(others.values()) <= ENVS_PER_ACTOR, figures
    assert figures["mask_errors"] == figures[f"mask_error/{kind}"] + sum(others.values()), figures
    log = (tmp_path / run_id / "logs" / "actor0.log").read_text()
    assert "Traceback" not in log, log[-3000:]
    _check_archive(tmp_path / run_id, kind, stop_refusals=sum(others.values()))


def _by_hand(tmp_path: Path, run_id: str, endpoint: str) -> list[str]:
    args = ["--set", f"run.id='{run_id}'", "--set", f"run.dir='{tmp_path / run_id}'",
            "--set", f"zenoh.connect=['{endpoint}']"]
    # Both kinds are answered at once (no route; a reply that does not decode): the run's short
    # mask timeout would only fire when a loaded machine delays this process's queryable.
    for item in TINY + RUN + ["actors.mask_timeout_s=30"]:
        args += ["--set", item]
    return args


@pytest.mark.parametrize("kind", ["no_service", "bad_reply"])
def test_actor_and_learner_run_to_the_budget_without_a_detector_that_answers(tmp_path: Path, kind: str) -> None:
    """No launcher (it always starts a detector): the learner and one actor by hand on a hub."""
    run_id = f"refuse-{kind.replace('_', '-')}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(ZenohConfig(), listen=[endpoint], connect=[])
    queryable = None
    if kind == "bad_reply":
        queryable = hub.declare_queryable(keys.mask_requests(run_id),
                                          lambda q: (q.reply(q.key_expr, b"\x00not a reply"), q.drop()))
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    common = [str(ROOT / "deploy/configs/smoke.toml")] + _by_hand(tmp_path, run_id, endpoint)
    learner = subprocess.Popen([sys.executable, "-m", "deploy.cli", "learner", *common], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    actor = subprocess.Popen([sys.executable, "-m", "deploy.cli", "actor", *common, "--id", "0"], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    stats: dict = {}

    def on_stats(sample) -> None:
        from protocol.messages import Stats
        message = Stats.decode(sample.payload.to_bytes())
        if message.role == "actor":
            stats.update(message.figures)

    sub = hub.declare_subscriber(keys.stats(run_id, "actor", "*"), on_stats)
    try:
        learner_out = finish(learner, 240)
        assert learner.returncode == 0, learner_out[-3000:]
        hub.put(keys.control(run_id), Control(command="stop", reason="test over").encode())
        actor_out = finish(actor, 60)
        assert actor.returncode == 0 and "Traceback" not in actor_out, actor_out[-3000:]
        assert stats.get(f"mask_error/{kind}", 0) > 0 and stats.get("mask_replies", 0) == 0, stats
    finally:
        sub.undeclare()
        if queryable is not None:
            queryable.undeclare()
        for p in (learner, actor):
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
                p.wait()
        hub.close()
    _check_archive(tmp_path / run_id, kind)


@pytest.mark.slow
def test_a_detector_refusing_at_random_for_a_minute_causes_no_restart(tmp_path: Path) -> None:
    run_id = "refuse-random"
    proc = launch(tmp_path, run_id, ["actors.count=1", "actors.envs_per_actor=2", "run.total_steps=10000000",
                                     "run.time_budget_s=60", "detector.backend='refusing'",
                                     "detector.refuse_kind='deadline'", "detector.refuse_prob=0.5",
                                     "detector.max_batch=1", "actors.mask_timeout_s=0.5"])
    out = finish(proc, 240)
    assert proc.returncode == 0, out[-3000:]
    table = read_processes(tmp_path / run_id)["processes"]
    assert all(p["restarts"] == 0 for p in table), table
    infos = read_infos(tmp_path / run_id)
    assert sum(i.mask_refusals.get("deadline", 0) for i in infos) > 0
    assert sum(i.steps for i in infos) > 0
    # Valid replies came between the refusals: some steps carry the oracle's box.
    assert any(len(b) for ep in iter_episodes(tmp_path / run_id, images=False) for b in ep.boxes)
