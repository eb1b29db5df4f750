"""One shape of a role and figures by name: the harness runs a role's loop (its stats timer,
bad-message counts, withdraw, close, last stats), the status line reads what the roles write,
and a real launch shows every figure a reader reads carried by some role's Stats."""

from __future__ import annotations

import threading
from pathlib import Path

from test_metric_names import ReadRecorder

from deploy.live_view import RATE, _key_figures
from deploy.status_line import all_mask_refusals, run_status
from protocol import keys
from protocol.messages import Stats
from protocol.metric_names import PPO, Episodes, Router
from protocol.metric_names import Actor as A
from protocol.metric_names import Detector as D
from protocol.metric_names import Learner as L
from protocol.metric_names import Role as M
from protocol.role import RoleHarness
from testkit.launching import Run
from testkit.poll import eventually


class Counting:
    """A role of the shape, on an injected clock: each step is one second, the fifth stops."""

    role, name, loop, withdraw_before_close = "detector", "counting", "counting loop", True

    def __init__(self, clock: list[float]) -> None:
        self.clock, self.stats_interval_s, self.steps = clock, 2.0, 0
        self.events: list[str] = []

    def setup(self, harness: RoleHarness) -> None:
        self.harness = harness
        harness.declare_alive()
        harness.bad_message("ack")  # what a subscription of the role would report
        harness.bad_message("ack")
        return None

    def step(self) -> int | None:
        self.steps += 1
        self.clock[0] += 1.0
        return 7 if self.steps == 5 else None

    def status(self) -> str:
        return "stopped" if self.events else f"step {self.steps}"

    def figures(self) -> dict[str, float]:
        return {"steps": float(self.steps)}

    def close(self) -> None:
        self.events.append(f"close, token held: {self.harness._token is not None}")


def test_the_harness_runs_the_loop_publishes_on_its_timer_counts_bad_messages_and_closes(loopback_config,
                                                                                         peer_session):
    peer = peer_session(loopback_config)
    received: list[Stats] = []
    sub = peer.declare_subscriber(keys.stats(loopback_config.run.id, "detector", "counting"),
                                  lambda s: received.append(Stats.decode(s.payload.to_bytes())))
    clock = [0.0]
    work = Counting(clock)
    harness = RoleHarness(loopback_config, work.role, work.name, clock=lambda: clock[0])
    # Zenoh says nothing when the subscription has reached the role's session: open it first,
    # wait until a probe is heard, then run the role on it.
    with harness:
        assert eventually(lambda: harness.publish_stats("probe", {}) or bool(received))
        assert harness.run(work) == 7, "the step's exit status is the role's"
        assert eventually(lambda: received[-1].status == "stopped")
    sub.undeclare()
    received = [s for s in received if s.status != "probe"]
    # Stats at steps 0, 2 and 4 (every 2 s of the injected clock), then the last one after close.
    assert [s.status for s in received] == ["step 0", "step 2", "step 4", "stopped"], [s.status for s in received]
    assert work.events == ["close, token held: False"], "withdrawn before close, as the role asked"
    last = received[-1].figures
    assert last["steps"] == 5 and last[M.bad_messages("ack")] == 2 and last[M.BAD_MESSAGES] == 2, last


def test_the_status_line_reads_the_learner_and_every_actor():
    latest = {("learner", "learner"): ReadRecorder({L.ENV_STEPS: 5120.0, L.VERSION: 5.0, L.LAG_MEAN: 0.4,
                                                    L.LAG_MAX: 1.0, Episodes.RECENT_SUCCESS_RATE: 0.125}),
              ("actor", "actor0"): ReadRecorder({A.STEPS_PER_S: 200.0, A.mask_error("deadline"): 10.0}),
              ("actor", "actor1"): ReadRecorder({A.STEPS_PER_S: 110.0, A.mask_error("deadline"): 1.0,
                                                 A.mask_error("timeout"): 2.0}),
              ("detector", "detector"): ReadRecorder({})}
    line = run_status(latest, 120.0, 12000, 4, 4)
    assert line == ("[  120 s] trained 5,120 / 12,000 steps  collect 310 steps/s  policy v5  lag 0.4 (max 1)  "
                    "success 0.12  alive 4/4"), line
    assert all_mask_refusals(latest) == "masks refused 13 (deadline 11, timeout 2)"
    assert run_status({}, 0.0, 100, 0, 3).startswith("[    0 s] trained 0 / 100 steps  collect 0 steps/s")


def test_every_figure_a_reader_reads_is_one_a_role_writes(tmp_path: Path) -> None:
    """A tiny launch (detector, learner, actor) and a router on its hub: the names each reader
    asks for are among those the roles' Stats carried (metrics.csv's columns are the learner's
    update figures, which its Stats carry too)."""
    from deploy.report import BOTH_PADS, CURVES
    from deploy.router import main as router_main
    from learner.metrics import PLOT_PANELS
    from protocol.config import SystemConfig, ZenohConfig
    from protocol.config_loading import load_config
    from protocol.session import free_port, open_session

    run_id = "figure-names"
    run = Run(tmp_path, run_id, ["actors.count=1", "run.total_steps=100000", "run.time_budget_s=200",
                                 "detector.stats_interval_s=0.5", "actors.stats_interval_s=0.5",
                                 "learner.stats_interval_s=0.5"])
    written: dict[str, set[str]] = {}
    lock = threading.Lock()

    def on_stats(sample) -> None:
        stats = Stats.decode(sample.payload.to_bytes())
        with lock:
            written.setdefault(stats.role, set()).update(stats.figures)

    sub = run.session.declare_subscriber(keys.stats(run_id, "*", "*"), on_stats)
    router_config = load_config(SystemConfig, overrides=[f"run.id='{run_id}'", "run.log_level='WARNING'",
                                                         f"zenoh.connect=['tcp/127.0.0.1:{run.port}']"])
    router_stop = threading.Event()
    router_endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = threading.Thread(target=router_main, args=(router_config, router_stop),
                              kwargs={"listen": [router_endpoint], "report_every_s": 0.5}, daemon=True)
    router.start()
    router_peer: list = []  # the router's own Stats, heard on a session of its own

    def connected() -> bool:
        try:
            router_peer.append(open_session(ZenohConfig(), listen=[], connect=[router_endpoint]))
        except RuntimeError:
            return False
        return True

    assert eventually(connected, 10.0, 0.2), "could not connect to the router"
    router_sub = router_peer[0].declare_subscriber(keys.stats(run_id, "router", "*"), on_stats)

    def seen(role: str, *names: str) -> bool:
        with lock:
            return set(names) <= written.get(role, set())

    try:
        assert eventually(lambda: seen("learner", L.UPDATE_S, Episodes.RECENT_RETURN, Episodes.RETURN)
                          and seen("actor", A.MASK_REPLIES) and seen("detector", D.SERVED)
                          and seen("router", Router.SESSIONS), 180), {r: sorted(n)[:8] for r, n in written.items()}
    finally:
        router_sub.undeclare()
        router_peer[0].close()
        router_stop.set()
        router.join(30)
        sub.undeclare()
        out = run.stop()
    assert "Traceback" not in out, out[-3000:]

    asked: dict[str, set[str]] = {}
    latest = {}
    for role in ("learner", "actor", "detector"):
        recorder = ReadRecorder({name: 1.0 for name in written[role]})
        _key_figures(role, recorder)  # the live view's row
        recorder.get(RATE[role])  # its steps/s column
        latest[(role, role if role != "actor" else "actor0")] = recorder
    run_status(latest, 1.0, 100, 3, 3)  # the live view's title and the launcher's line
    for (role, _), recorder in latest.items():
        asked[role] = set(recorder.asked)
    # The report's curves and the learner's plot read metrics.csv: the learner's update figures.
    asked["learner"] |= {name for _, _, names in CURVES for name in names} | set(BOTH_PADS) | {L.ENV_STEPS, Episodes.RECENT_SUCCESS_RATE}
    asked["learner"] |= {name for _, names in PLOT_PANELS for name in names}
    assert {L.LAG_MEAN, Episodes.RECENT_SUCCESS_RATE, PPO.POLICY_LOSS} <= asked["learner"], asked
    assert A.STEPS_PER_S in asked["actor"] and D.BATCH_MEAN in asked["detector"], asked
    missing = {role: sorted(names - written[role]) for role, names in asked.items() if names - written[role]}
    assert not missing, f"read but written by no role: {missing}"
    csv_columns = (tmp_path / run_id / "metrics.csv").read_text().splitlines()[0].split(",")
    # A per-goal figure (success_rate/block) is in an update's row only when an episode of that
    # goal ended in its batch, so the Stats heard may have missed that member: its family counts.
    families = {name.split("/")[0] for name in written["learner"]}
    unwritten = sorted(c for c in csv_columns if c not in written["learner"] and c.split("/")[0] not in families)
    assert not unwritten, unwritten
