"""One learner's intake limit: offered env steps/s against what it takes in and trains on.

What it measures. A real learner process (``learner.process.main``, spawned the way the
launcher spawns it, logging to ``<run dir>/learner.log``) configured by
``deploy/configs/cpu_learn.toml`` (its learner section: batches of 4096 steps, 4 epochs of
512, 256 hidden units, one torch thread; its chunks of 64 steps from 4 envs an actor)
with an env of ``--image-size`` px and goal mode ``mask`` (``--set`` changes any setting,
e.g. ``learner.device='cuda'`` or ``actors.chunk_steps=256``), and ``--producers``
synthetic actor processes. Each producer does what an actor does on the learner's side of the wire and
nothing else: it asks for the newest weights and subscribes to new ones (their version is
every chunk's ``policy_versions``, their ``learner_id`` its ``to_learner``), numbers its
chunks (``sender_id``, ``sequence``), sends correctly shaped TrajectoryChunks of random
observations (``actors.chunk_steps`` steps, rotating over ``actors.envs_per_actor`` envs,
an episode ending every ``env.max_steps`` steps) with congestion control BLOCK, counts the
acks (``ChunkAck.chunks_received`` of its learner), pauses past
``actors.max_chunks_in_flight`` unacknowledged chunks or when it holds as many untrained
chunks as an actor would (the bound ``docs/ARCHITECTURE.md`` describes: in-flight limit
plus twice its share of a batch, plus 2), and asks for newer weights every
``actors.weights_check_s``. It never steps an env, so the learner, not the actors, is
what runs out. The learner has no registration step: chunks of the right run, shapes and
versions are all it checks.

For each offered rate (``--rates``, env steps/s in total, split evenly over the
producers) the producers send on a fixed schedule for ``--warmup`` s, then a window of
``--window`` s is measured: steps and chunks per second the producers sent, the steps
and chunks per second the learner accepted (its receiver thread's ``steps_received``,
between the first and last Stats inside the window; ``taken_chunks_per_s`` in the JSON is
what its training thread took, ``chunks_received``), the env steps per second it trained
on (``env_steps``: updates x the batch) and the updates, the ack
latency (send to the first ack that counts the chunk, p50 / p95 / max) and the share of
producer time paused by flow control (throttled). The knee is the first rate at which
the learner accepted less than ``1 - --tolerance`` of what was offered; the intake limit
is the most it accepted at any rate. When the producers sent less than offered without
being throttled, the machine, not the learner, set the limit: the table says
``producers short``. At the end the producers stop and the learner must account for
every chunk they sent (``drained``; ``lost`` otherwise). ``--mode collect_only`` runs
the learner with ``learner.epochs=0`` (what ``benchmarks/system/system_throughput.py`` calls
collect-only: it decodes, acknowledges, assembles batches and publishes versions, no
gradient steps), which isolates intake from training.

For the capacity plan (docs/scaling.md), on a quiet machine, the learner on the device
it would have in a run (the learner's ``learner.device`` default picks CUDA when present)::

    .venv/bin/python -m benchmarks.parts.learner_intake --image-size 48 --producers 4 \\
        --rates 500,1000,2000,4000,8000,16000 --warmup 20 --window 60 \\
        --json results/benchmarks/learner_intake_48.json
    .venv/bin/python -m benchmarks.parts.learner_intake --image-size 224 --producers 4 \\
        --rates 250,500,1000,2000,4000 --warmup 30 --window 90 \\
        --json results/benchmarks/learner_intake_224.json

and the same two with ``--mode collect_only`` (``..._collect_only.json``): about 8 and 10
minutes each, one learner and the producers for the whole sweep. A window
must hold several updates (the table's ``updates`` column) for its trained figure to
mean anything: at 224 px on a CPU an update of 4096 steps takes minutes, so measure
224 px with the learner on a GPU or give it ``--window`` of several update times.
"""

from __future__ import annotations

import argparse
import collections
import multiprocessing as mp
import os
import queue
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.record import (
    ROOT,
    write_json,
)
from protocol import keys
from protocol.config import SystemConfig
from protocol.config_loading import from_dict, load_config, to_dict
from protocol.messages import (
    ChunkAck,
    Control,
    PolicyWeights,
    TrajectoryChunk,
)
from protocol.metric_names import Learner as M
from protocol.session import free_port, open_session
from protocol.spaces import action_dim, observation_shapes
from protocol.stats_watch import StatsWatch
from testkit.chunks import episode_summary, make_chunk, random_obs
from testkit.poll import wait_until

BASE_CONFIG = ROOT / "deploy" / "configs" / "cpu_learn.toml"
DEFAULT_RATES = {48: "500,1000,2000,4000,8000,16000", 224: "250,500,1000,2000,4000"}


# --- the run's config ------------------------------------------------------------------------
def build_config(image_size: int, producers: int, mode: str, run_dir: str, hub: str,
                 overrides: list[str] = ()) -> SystemConfig:
    """cpu_learn.toml's learner section, an env of ``image_size`` px with goal masks, the
    learner never stopping by itself, no archive, Zenoh on loopback through ``hub``."""
    settings = [
        f"run.id='intake{uuid.uuid4().hex[:8]}'", f"run.dir='{run_dir}'", "run.total_steps=10000000000",
        "run.time_budget_s=0", "run.log_level='WARNING'", f"env.image_size={image_size}",
        "env.goal_mode='mask'", f"actors.count={producers}", "archive.enabled=false",
        "learner.stats_interval_s=0.5", "learner.checkpoint_interval_s=100000",
        f"zenoh.connect=['{hub}']", "zenoh.listen=['tcp/127.0.0.1:0']",
    ]
    if mode == "collect_only":
        settings.append("learner.epochs=0")
    return load_config(SystemConfig, BASE_CONFIG, settings + list(overrides))


def held_bound(config: SystemConfig) -> int:
    """Untrained chunks an actor holds before it pauses (docs/ARCHITECTURE.md, "Learner")."""
    a = config.actors
    share = -(-2 * config.learner.steps_per_update // max(a.chunk_steps * max(a.count, 1), 1))
    return a.max_chunks_in_flight + share + 2


# --- a producer: an actor as far as the learner can tell -------------------------------------
class Producer:
    """One synthetic actor process's link to the learner (runs in its own process)."""

    def __init__(self, config: SystemConfig, actor_id: int, seed: int, counters: Any = None,
                 pool_size: int = 3) -> None:
        import zenoh

        self.config, self.actor_id, self.run = config, actor_id, config.run.id
        self.session = open_session(config.zenoh)
        self.sender_id = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.lock = threading.Lock()
        self.version, self.learner_id = -1, ""
        self.acked = 0  # chunks_received of the current learner
        self.trained_through = -1
        self.sent = 0  # chunks sent to the current learner (sequence numbers go on across learners)
        self.sequence = 0
        self.unacked_at: collections.deque[tuple[int, float]] = collections.deque()  # (send index, sent)
        self.events: dict[str, list] = {"sends": [], "acks": [], "pauses": []}
        self.counters = counters  # shared with the benchmark: chunks sent, steps sent, chunks acked
        self.learner_changes = 0
        self.shapes, self.action_dim = observation_shapes(config.env), action_dim(config.env)
        rng = np.random.default_rng(seed)
        steps = config.actors.chunk_steps
        self.pool = [self._observations(rng, steps) for _ in range(pool_size)]
        self.rng = rng
        self.envs = config.actors.envs_per_actor
        self.episode_steps = [0] * self.envs
        self.chunk_index = [0] * self.envs
        self.episodes = 0
        self.max_held = held_bound(config)
        self.publisher = self.session.declare_publisher(
            keys.trajectories(self.run, actor_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self.subs = [
            self.session.declare_subscriber(keys.weights(self.run), self._on_weights),
            self.session.declare_subscriber(keys.chunk_acks(self.run, actor_id), self._on_ack),
        ]
        self.last_ask = time.monotonic()

    def _observations(self, rng: np.random.Generator, steps: int) -> dict[str, np.ndarray]:
        obs = {}
        for key, shape in self.shapes.items():
            if len(shape) == 3:  # images and masks: uint8 (a mask is 0 or 255)
                data = rng.integers(0, 256, (steps, *shape), dtype=np.uint8)
                obs[key] = np.where(data > 200, 255, 0).astype(np.uint8) if key == "goal_mask" else data
            else:
                obs[key] = rng.standard_normal((steps, *shape)).astype(np.float32)
        return obs

    # Zenoh callbacks: they only record.
    def _take_weights(self, weights: PolicyWeights) -> None:
        with self.lock:
            if weights.run_id != self.run:
                return
            if weights.learner_id != self.learner_id:  # a (new) learner: its counts start at 0
                self.learner_changes += int(bool(self.learner_id))
                self.learner_id, self.version = weights.learner_id, weights.version
                self.acked, self.sent = 0, 0
                self.unacked_at.clear()
            else:
                self.version = max(self.version, weights.version)

    def _on_weights(self, sample: Any) -> None:
        try:
            self._take_weights(PolicyWeights.decode(sample.payload.to_bytes()))
        except ValueError:
            pass

    def _on_ack(self, sample: Any) -> None:
        try:
            ack = ChunkAck.decode(sample.payload.to_bytes())
        except ValueError:
            return
        now, wall = time.monotonic(), time.time()
        with self.lock:
            if ack.learner_id != self.learner_id:
                return
            if ack.sender_id == self.sender_id:
                self.trained_through = max(self.trained_through, ack.trained_through)
            self.acked = max(self.acked, ack.chunks_received)
            while self.unacked_at and self.unacked_at[0][0] < self.acked:
                _, sent_at = self.unacked_at.popleft()
                self.events["acks"].append((wall, now - sent_at))
                if self.counters is not None:
                    self.counters[2] += 1

    def fetch_weights(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for reply in self.session.get(keys.latest_weights(self.run), timeout=2.0):
                if reply.ok is not None:
                    try:
                        self._take_weights(PolicyWeights.decode(reply.ok.payload.to_bytes()))
                    except ValueError:
                        pass
            if self.learner_id:
                return True
            time.sleep(0.2)
        return False

    def _ask_for_newer(self) -> None:
        every = self.config.actors.weights_check_s
        if not every or time.monotonic() - self.last_ask < every:
            return
        self.last_ask = time.monotonic()

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                try:
                    self._take_weights(PolicyWeights.decode(reply.ok.payload.to_bytes()))
                except ValueError:
                    pass

        self.session.get(keys.newer_weights(self.run, self.learner_id, self.version), handler=on_reply,
                         timeout=max(1.0, every))

    def must_pause(self) -> bool:
        with self.lock:
            unacknowledged = self.sent - self.acked
            held = self.sequence - 1 - self.trained_through
        return unacknowledged > self.config.actors.max_chunks_in_flight or held >= self.max_held

    def chunk(self) -> TrajectoryChunk:
        steps, env = self.config.actors.chunk_steps, self.sequence % self.envs
        obs = self.pool[self.sequence % len(self.pool)]
        truncated = np.zeros(steps, bool)
        episodes = []
        with self.lock:
            version, learner = self.version, self.learner_id
        end = self.config.env.max_steps - self.episode_steps[env] - 1
        while end < steps:
            truncated[end] = True
            episodes.append(episode_summary(
                self.actor_id, env_id=env, episode=self.episodes, seed=self.episodes,
                length=self.config.env.max_steps, policy_version_first=version, policy_version_last=version))
            self.episodes += 1
            end += self.config.env.max_steps
        self.episode_steps[env] = (self.episode_steps[env] + steps) % self.config.env.max_steps
        chunk = make_chunk(
            steps, self.action_dim, rng=self.rng, version=version, run_id=self.run, actor_id=self.actor_id,
            env_id=env, chunk_index=self.chunk_index[env], rewards=self.rng.standard_normal(steps).astype(np.float32) * 0.1,
            truncated=truncated, obs=obs, episodes=episodes, collect_s=0.0, sender_id=self.sender_id,
            sequence=self.sequence, to_learner=learner,
        )
        self.chunk_index[env] += 1
        return chunk

    def send(self) -> int:
        chunk = self.chunk()
        payload = chunk.encode()
        with self.lock:
            self.unacked_at.append((self.sent, time.monotonic()))
            self.sent += 1
        self.sequence += 1
        self.publisher.put(payload)
        self.events["sends"].append((time.time(), chunk.steps))
        return chunk.steps

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.publisher.undeclare()
        self.session.close()


def producer_main(config_data: dict, actor_id: int, commands: Any, results: Any, sent: Any,
                  parent_pid: int) -> None:
    """Child process: wait for weights, then send at the commanded rate until told to stop."""
    from deploy.processes import die_with_parent

    die_with_parent(parent_pid)
    config = from_dict(SystemConfig, config_data)
    producer = Producer(config, actor_id, seed=actor_id, counters=sent)
    try:
        if not producer.fetch_weights(120.0):
            results.put(("failed", actor_id, "no weights from the learner in 120 s"))
            return
        results.put(("ready", actor_id, None))
        rate, next_send, pause_started = 0.0, time.monotonic(), None
        interval = float("inf")
        while True:
            try:
                command, value = commands.get_nowait()
                if command == "stop":
                    break
                rate = float(value)
                interval = config.actors.chunk_steps / rate if rate > 0 else float("inf")
                next_send = time.monotonic()
            except queue.Empty:
                pass
            producer._ask_for_newer()
            if rate <= 0:
                time.sleep(0.01)
                continue
            if producer.must_pause():
                if pause_started is None:
                    pause_started = time.time()
                time.sleep(0.002)
                continue
            if pause_started is not None:  # an actor that paused lost that time; it does not catch up
                producer.events["pauses"].append((pause_started, time.time()))
                pause_started, next_send = None, time.monotonic()
            now = time.monotonic()
            if now < next_send:
                time.sleep(min(next_send - now, 0.005))
                continue
            steps = producer.send()
            with sent.get_lock():
                sent[0] += 1
                sent[1] += steps
            # Behind schedule (this process short of CPU): at most one chunk of catching up.
            next_send = max(next_send + interval, time.monotonic() - interval)
        if pause_started is not None:
            producer.events["pauses"].append((pause_started, time.time()))
        results.put(("events", actor_id, {**producer.events, "learner_changes": producer.learner_changes}))
    finally:
        producer.close()


# --- the learner's stats ---------------------------------------------------------------------
def learner_samples(stats: StatsWatch) -> list[tuple[float, dict[str, float]]]:
    """Every Stats the learner published so far, as (its unix time, figures)."""
    with stats.lock:
        return [(s.unix_time, dict(s.figures)) for s in stats.history or []]


# --- one window's figures (pure: the test and the table read the same) -----------------------
def _pair(stats: list[tuple[float, dict]], t0: float, t1: float) -> tuple[tuple, tuple] | None:
    """The first and last Stats inside [t0, t1]; with fewer than two there, the last before
    t0 and the first after t1 (a window shorter than an update)."""
    inside = [s for s in stats if t0 <= s[0] <= t1]
    if len(inside) >= 2:
        return inside[0], inside[-1]
    before = [s for s in stats if s[0] < t0]
    after = [s for s in stats if s[0] > t1]
    if before and after:
        return before[-1], after[0]
    return None


def _overlap(intervals: list[tuple[float, float]], t0: float, t1: float) -> float:
    return sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in intervals)


def window_figures(offered: float, t0: float, t1: float, events: list[dict], stats: list,
                   chunk_steps: int) -> dict[str, Any]:
    """Figures of one measurement window [t0, t1] (unix seconds) at ``offered`` steps/s.

    Accepted is what the learner's receiver thread took in (``steps_received``; chunks are
    that over ``chunk_steps``, every chunk being that long); ``taken_chunks_per_s`` is what
    its training thread took from it (``chunks_received``), which waits during updates."""
    span = max(t1 - t0, 1e-9)
    sends = [s for e in events for s in e["sends"] if t0 <= s[0] < t1]
    acks = sorted(lat for e in events for (t, lat) in e["acks"] if t0 <= t < t1)
    throttled = sum(_overlap(e["pauses"], t0, t1) for e in events) / (span * max(len(events), 1))
    row: dict[str, Any] = {
        "offered_steps_per_s": offered,
        "sent_steps_per_s": sum(n for _, n in sends) / span,
        "sent_chunks_per_s": len(sends) / span,
        "acked_chunks_per_s": len(acks) / span,
        "ack_latency_p50_ms": 1000 * float(np.percentile(acks, 50)) if acks else None,
        "ack_latency_p95_ms": 1000 * float(np.percentile(acks, 95)) if acks else None,
        "ack_latency_max_ms": 1000 * float(max(acks)) if acks else None,
        "throttled_fraction": throttled,
        "window_s": span,
    }
    pair = _pair(stats, t0, t1)
    if pair is None:
        row.update({"accepted_steps_per_s": None, "accepted_chunks_per_s": None, "taken_chunks_per_s": None,
                    "trained_steps_per_s": None, "updates": None, "stats_span_s": 0.0})
        return row
    (s0, f0), (s1, f1) = pair
    dt = max(s1 - s0, 1e-9)

    def delta(name: str) -> float:
        return float(f1.get(name, 0.0)) - float(f0.get(name, 0.0))

    row.update({
        "accepted_steps_per_s": delta(M.STEPS_RECEIVED) / dt,
        "accepted_chunks_per_s": delta(M.STEPS_RECEIVED) / chunk_steps / dt,
        "taken_chunks_per_s": delta(M.CHUNKS_RECEIVED) / dt,
        "trained_steps_per_s": delta(M.ENV_STEPS) / dt,
        "updates": delta(M.UPDATE),
        "update_s_last": f1.get(M.UPDATE_S),
        "samples_dropped_stale": delta(M.SAMPLES_DROPPED_STALE),
        "chunks_rejected": delta(M.CHUNKS_REJECTED),
        "stats_span_s": dt,
    })
    # What an update could train per second: the batch over the update's own time.
    if f1.get(M.UPDATE_S):
        row["learn_steps_per_s_last_update"] = f1.get(M.LEARN_STEPS_PER_S)
    return row


def verdict(row: dict[str, Any], tolerance: float) -> str:
    """'ok' (accepted what was offered), 'throttled' (the learner's flow control held the
    producers back), 'producers short' (they could not send the rate, unthrottled) or
    'behind' (accepted less, no throttling seen: chunks waiting or lost)."""
    offered, accepted = row["offered_steps_per_s"], row["accepted_steps_per_s"]
    if accepted is None:
        return "no stats"
    if accepted >= (1 - tolerance) * offered:
        return "ok"
    if row["throttled_fraction"] > 0.01:
        return "throttled"
    if row["sent_steps_per_s"] < (1 - tolerance) * offered:
        return "producers short"
    return "behind"


def knee(rows: list[dict[str, Any]], tolerance: float) -> dict[str, Any]:
    """The first offered rate accepted short of ``1 - tolerance`` of it, and the intake limit
    (the most accepted at any rate)."""
    accepted = [r["accepted_steps_per_s"] for r in rows if r["accepted_steps_per_s"] is not None]
    limit = max(accepted) if accepted else None
    for r in sorted(rows, key=lambda r: r["offered_steps_per_s"]):
        if r["verdict"] != "ok":
            return {"knee_offered_steps_per_s": r["offered_steps_per_s"], "knee_reason": r["verdict"],
                    "intake_limit_steps_per_s": limit}
    return {"knee_offered_steps_per_s": None, "knee_reason": "none (every rate accepted)",
            "intake_limit_steps_per_s": limit}


# --- the measurement -------------------------------------------------------------------------
def measure(image_size: int, producers: int, rates: list[float], window_s: float, warmup_s: float,
            mode: str = "train", overrides: list[str] = (), tolerance: float = 0.05,
            drain_s: float = 120.0, run_dir: str | None = None, say: Any = print) -> dict[str, Any]:
    """Run the sweep; -> figures (settings, one row per rate, the knee, the drain's counts)."""
    from deploy.processes import role_entry

    run_dir = run_dir or tempfile.mkdtemp(prefix="gcrl-intake-")
    hub = f"tcp/127.0.0.1:{free_port()}"
    config = build_config(image_size, producers, mode, run_dir, hub, overrides)
    spawn = mp.get_context("spawn")
    hub_session = open_session(config.zenoh, listen=[hub], connect=[])
    stats = StatsWatch(hub_session, config.run.id, "learner", "learner", keep_history=True)
    log_path = os.path.join(run_dir, "learner.log")
    os.makedirs(run_dir, exist_ok=True)
    learner = spawn.Process(target=role_entry, args=("learner", to_dict(config), log_path, {}, os.getpid()),
                            name="learner", daemon=False)
    commands = [spawn.Queue() for _ in range(producers)]
    results = spawn.Queue()
    counters = [spawn.Array("q", 3) for _ in range(producers)]  # chunks sent, steps sent, chunks acked
    procs: list[Any] = []
    events: dict[int, dict] = {}

    def learner_alive() -> None:
        if not learner.is_alive():
            tail = Path(log_path).read_text(errors="replace")[-2000:] if os.path.exists(log_path) else ""
            raise RuntimeError(f"the learner exited ({learner.exitcode}):\n{tail}")

    def result(kind: str, timeout_s: float, waiting: set[int]) -> tuple[int, Any]:
        """The next report of ``kind`` from the producers ``waiting`` (one of them dead says so)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                got, i, detail = results.get(timeout=0.5)
            except queue.Empty:
                dead = [procs[i].name for i in sorted(waiting) if not procs[i].is_alive()]
                if dead or time.monotonic() > deadline:
                    raise RuntimeError(f"no {kind!r} from the producers ({', '.join(dead) or 'none'} exited)") from None
                continue
            if got == "failed":
                raise RuntimeError(f"producer {i}: {detail}")
            if got == kind:
                return i, detail

    def weights_served() -> bool:
        return any(r.ok is not None for r in hub_session.get(keys.latest_weights(config.run.id), timeout=1.0))

    started = time.monotonic()
    try:
        learner.start()
        # The producers start beside it and ask for its weights until it serves them.
        procs = [spawn.Process(target=producer_main, name=f"producer{i}", daemon=False,
                               args=(to_dict(config), i, commands[i], results, counters[i], os.getpid()))
                 for i in range(producers)]
        for p in procs:
            p.start()
        wait_until(weights_served, 180, "the learner's first weights", check=learner_alive)
        ready: set[int] = set()
        while len(ready) < producers:
            ready.add(result("ready", 180, set(range(producers)) - ready)[0])
        say(f"  learner and {producers} producers up after {time.monotonic() - started:.1f} s")
        windows = []
        for rate in rates:
            for q in commands:
                q.put(("rate", rate / producers))
            time.sleep(warmup_s)
            t0 = time.time()
            time.sleep(window_s)
            t1 = time.time()
            learner_alive()
            windows.append((rate, t0, t1))
            seen = window_figures(rate, t0, t1, [], learner_samples(stats), config.actors.chunk_steps)
            if seen["accepted_steps_per_s"] is None:
                say(f"  offered {rate:.0f} steps/s: no learner stats in the window")
            else:  # the learner's side now; the producers' (sent, acks, throttling) after the drain
                say(f"  offered {rate:.0f} steps/s: accepted {seen['accepted_steps_per_s']:.0f}, trained "
                    f"{seen['trained_steps_per_s']:.0f} steps/s, {seen['updates']:.0f} updates "
                    f"(learner at version {stats.figure('learner', 'learner', M.VERSION):.0f})")
        for q in commands:
            q.put(("rate", 0))
        # Drain: every chunk sent must be taken in. A put may still be blocked: wait until the
        # producers' counts hold still for a second.
        sent_chunks, steady_since = -1, time.monotonic()
        while time.monotonic() - steady_since < 1.0:
            time.sleep(0.1)
            now_sent = sum(c[0] for c in counters)
            if now_sent != sent_chunks:
                sent_chunks, steady_since = now_sent, time.monotonic()
        sent_steps = sum(c[1] for c in counters)
        drained = True
        try:
            wait_until(lambda: stats.figures("learner", "learner").get(M.CHUNKS_RECEIVED, 0) >= sent_chunks
                  and sum(c[2] for c in counters) >= sent_chunks, drain_s,
                  f"the learner to take in and acknowledge all {sent_chunks} chunks", check=learner_alive)
        except (AssertionError, RuntimeError) as exc:  # not drained in time; the learner exited
            say(f"  {exc}")
            drained = False
        say(f"  drained after {time.monotonic() - started:.1f} s")
        for q in commands:
            q.put(("stop", None))
        while len(events) < producers:
            i, detail = result("events", 60, set(range(producers)) - set(events))
            events[i] = detail
        final = stats.figures("learner", "learner")
    finally:
        for q in commands:
            q.put(("stop", None))
        for p in procs:
            p.join(30)
            if p.is_alive():
                p.terminate()
                p.join(5)
        if learner.is_alive():
            hub_session.put(keys.control(config.run.id), Control(command="stop", reason="benchmark done").encode())
            learner.join(120)
        if learner.is_alive():
            learner.terminate()
            learner.join(30)
        stats.close()
        hub_session.close()
        say(f"  learner stopped after {time.monotonic() - started:.1f} s")

    samples = learner_samples(stats)
    settings = {
        "image_size": image_size, "producers": producers, "mode": mode,
        "chunk_steps": config.actors.chunk_steps, "envs_per_actor": config.actors.envs_per_actor,
        "max_chunks_in_flight": config.actors.max_chunks_in_flight, "held_bound": held_bound(config),
        "steps_per_update": config.learner.steps_per_update, "minibatch_size": config.learner.minibatch_size,
        "epochs": config.learner.epochs, "hidden": config.learner.hidden,
        "torch_threads": config.learner.torch_threads, "device": config.learner.device,
        "device_resolved": _resolved_device(config.learner.device),
        "precision": config.learner.precision, "max_policy_lag": config.learner.max_policy_lag,
        "window_s": window_s, "warmup_s": warmup_s, "tolerance": tolerance,
        "chunk_bytes": chunk_bytes(config), "overrides": list(overrides),
    }
    rows = []
    for rate, t0, t1 in windows:
        row = window_figures(rate, t0, t1, list(events.values()), samples, config.actors.chunk_steps)
        row["verdict"] = verdict(row, tolerance)
        rows.append(row)
    acked_total = sum(len(e["acks"]) for e in events.values())
    return {
        # The learner's own account of each update (its metrics.csv): at 224 px on a CPU one
        # update takes longer than a window, so the windows alone would show no training.
        "learner_updates": learner_updates(Path(run_dir) / "metrics.csv"),
        "settings": settings, "rates": rows, **knee(rows, tolerance),
        "total_chunks_sent": float(sent_chunks), "total_steps_sent": float(sent_steps),
        "total_chunks_accepted": float(final.get(M.CHUNKS_RECEIVED, 0.0)),
        "total_steps_accepted": float(final.get(M.STEPS_RECEIVED, 0.0)),
        "total_chunks_acked": float(acked_total),
        "chunks_rejected": float(final.get(M.CHUNKS_REJECTED, 0.0)),
        "chunks_for_another_learner": float(final.get(M.CHUNKS_FOR_ANOTHER_LEARNER, 0.0)),
        "learner_changes": float(sum(e["learner_changes"] for e in events.values())),
        "drained": drained, "lost_chunks": float(max(0.0, sent_chunks - final.get(M.CHUNKS_RECEIVED, 0.0))),
        "updates": float(final.get(M.UPDATE, 0.0)),
    }


def learner_updates(metrics_csv: Path) -> list[dict[str, float]]:
    """Each update the learner logged: its env steps, seconds, and env steps/s trained."""
    from protocol.metrics_csv import read_metrics

    if not metrics_csv.is_file():
        return []
    keys = ("update", "env_steps", "update_s", "learn_steps_per_s")
    return [{k: float(row[k]) for k in keys if k in row} for row in read_metrics(metrics_csv)]


def _resolved_device(name: str) -> str:
    """The device the learner picked on this machine (the same rule, ``protocol.devices``)."""
    from protocol.devices import pick_device

    try:
        return str(pick_device(name, "learner.device"))
    except RuntimeError as exc:
        return f"? ({exc})"


def example_chunk(config: SystemConfig, rng: np.random.Generator | None = None) -> TrajectoryChunk:
    """One chunk of this config's shapes: random observations with ``rng``, zeros without
    (its arrays travel raw, so the encoded size is the same either way)."""
    steps = config.actors.chunk_steps
    return make_chunk(steps, action_dim(config.env), run_id=config.run.id, log_probs=np.zeros(steps, np.float32),
                      obs=random_obs(observation_shapes(config.env), steps, rng), sender_id="0-00000000", sequence=0,
                      to_learner="0-00000000")


def chunk_bytes(config: SystemConfig) -> int:
    """Encoded size of one chunk of this config."""
    return len(example_chunk(config).encode())


def table(figures: dict[str, Any]) -> str:
    def num(value: Any, fmt: str = "8.0f") -> str:
        return format(value, fmt) if isinstance(value, (int, float)) else format("-", ">" + fmt.split(".")[0])

    s = figures["settings"]
    trained = "batched" if s["mode"] == "collect_only" else "trained"  # epochs=0: batches, no gradient steps
    lines = [
        f"learner intake, {s['image_size']} px, mode {s['mode']}, {s['producers']} producers, chunks of "
        f"{s['chunk_steps']} steps (~{s['chunk_bytes'] / 1e6:.2f} MB), batch {s['steps_per_update']} x "
        f"{s['epochs']} epochs, device {s['device_resolved']}",
        f"{'offered':>8} {'sent':>8} {'accepted':>8} {'chunks/s':>8} {trained:>8} {'updates':>7} "
        f"{'ack p50':>8} {'ack p95':>8} {'throttle':>8} {'stats':>6}  verdict",
        f"{'steps/s':>8} {'steps/s':>8} {'steps/s':>8} {'accepted':>8} {'steps/s':>8} {'':>7} "
        f"{'ms':>8} {'ms':>8} {'share':>8} {'span s':>6}",
    ]
    for r in figures["rates"]:
        lines.append(
            f"{r['offered_steps_per_s']:8.0f} {r['sent_steps_per_s']:8.0f} {num(r['accepted_steps_per_s'])} "
            f"{num(r['accepted_chunks_per_s'], '8.1f')} {num(r['trained_steps_per_s'])} {num(r['updates'], '7.0f')} "
            f"{num(r['ack_latency_p50_ms'], '8.1f')} {num(r['ack_latency_p95_ms'], '8.1f')} "
            f"{r['throttled_fraction']:8.2f} {r['stats_span_s']:6.1f}  {r['verdict']}")
    knee_at = figures["knee_offered_steps_per_s"]
    limit = figures["intake_limit_steps_per_s"]
    lines.append(f"knee: {'none up to the highest rate' if knee_at is None else f'{knee_at:.0f} steps/s offered'}"
                 f" ({figures['knee_reason']}); intake limit (most accepted): {num(limit, '.0f')} steps/s")
    updates = figures.get("learner_updates", [])
    if updates:
        lines.append(f"the learner's updates: {len(updates)}, "
                     + ", ".join(f"{u.get('update_s', float('nan')):.1f} s" for u in updates[:8])
                     + f"; {np.median([u.get('learn_steps_per_s', float('nan')) for u in updates]):.0f} env steps/s"
                     " trained in each (median)")
    lines.append(f"drain: {figures['total_chunks_sent']:.0f} chunks sent, {figures['total_chunks_accepted']:.0f} "
                 f"taken in, {figures['total_chunks_acked']:.0f} acknowledged"
                 f"{'' if figures['drained'] else ' (NOT drained)'}; load average {os.getloadavg()[0]:.1f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image-size", type=int, default=48, help="env.image_size (48: cpu_learn, 224: the paper)")
    parser.add_argument("--producers", type=int, default=4, help="synthetic actor processes")
    parser.add_argument("--rates", default=None,
                        help="offered env steps/s in total, comma-separated (default by image size: "
                             + "; ".join(f"{k}: {v}" for k, v in DEFAULT_RATES.items()) + ")")
    parser.add_argument("--window", type=float, default=30.0, help="seconds measured per rate")
    parser.add_argument("--warmup", type=float, default=10.0, help="seconds at each rate before its window")
    parser.add_argument("--mode", choices=("train", "collect_only"), default="train",
                        help="collect_only: learner.epochs=0 (decode, ack, batch; no gradient steps)")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="accepted below (1 - this) x offered is past the knee")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="any config setting, e.g. learner.device='cuda' or actors.chunk_steps=256 (repeatable)")
    parser.add_argument("--drain", type=float, default=120.0,
                        help="seconds to wait at the end for every chunk sent to be taken in (a slow CPU's "
                             "224 px update takes longer than the default)")
    parser.add_argument("--json", dest="json_path", help="write the figures (with provenance) here")
    args = parser.parse_args(argv)
    rates = [float(r) for r in (args.rates or DEFAULT_RATES.get(args.image_size, DEFAULT_RATES[48])).split(",")]
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    figures = measure(args.image_size, args.producers, rates, args.window, args.warmup, args.mode,
                      args.overrides, args.tolerance, drain_s=args.drain)
    print(table(figures))
    if args.json_path:
        write_json(args.json_path, "learner_intake", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
