"""What the launcher shows while a run goes: who is alive, throughput, lag, success, detector."""

from __future__ import annotations

import time
from typing import Any

from protocol import keys
from protocol.metric_names import Actor as A
from protocol.metric_names import Detector as D
from protocol.metric_names import Inference as I
from protocol.metric_names import Learner as L
from protocol.stats_watch import StatsWatch

RATE = {"actor": A.STEPS_PER_S, "learner": L.COLLECT_STEPS_PER_S_OVERALL,  # the table's steps/s column
        "detector": D.REQUESTS_PER_S, "inference": I.OBSERVATIONS_PER_S}


class RunMonitor(StatsWatch):
    """Every process's Stats (``StatsWatch``) and liveliness over Zenoh (callbacks only store)."""

    def __init__(self, session: Any, run_id: str) -> None:
        super().__init__(session, run_id)
        self.stats = self.latest  # (role, name) -> its latest Stats, read under ``lock``
        self.alive: dict[tuple[str, str], bool | None] = {}
        self.alive_changed: dict[tuple[str, str], float] = {}
        self._alive_sub = session.liveliness().declare_subscriber(keys.liveliness(run_id, "*", "*"), self._on_alive,
                                                                  history=True)

    @property
    def bad_messages(self) -> int:
        return self.undecodable

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        try:
            role_name = keys.parse_liveliness(str(sample.key_expr))
        except ValueError:
            return
        with self.lock:
            self.alive[role_name] = sample.kind == zenoh.SampleKind.PUT
            self.alive_changed[role_name] = time.monotonic()

    def close(self) -> None:
        super().close()
        self._alive_sub.undeclare()


def render_table(monitor: RunMonitor, processes: list[Any], elapsed_s: float, total_steps: int) -> Any:
    from rich.table import Table

    from deploy.status_line import run_status

    alive = sum(p.alive for p in processes)
    title = "gcrl run " + run_status(latest_figures(monitor), elapsed_s, total_steps, alive, len(processes))
    table = Table(title=title, expand=True)
    for column in ("process", "pid", "alive", "status", "steps/s", "key figures", "restarts"):
        table.add_column(column)
    for proc in processes:
        role, name = proc.role, proc.name
        with monitor.lock:
            stats = monitor.stats.get((role, name))
            alive = monitor.alive.get((role, name))
        silent = monitor.silent_for(role, name)
        status = stats.status if stats else "starting"
        if silent is not None and silent > 10:
            status = f"SILENT {silent:.0f} s"
        if not proc.alive:
            status = f"exited ({proc.exitcode})" if not proc.gave_up else "gave up"
        figures = stats.figures if stats else {}
        table.add_row(
            name, str(proc.process.pid if proc.process else "-"),
            {True: "yes", False: "no", None: "?"}[alive], status,
            f"{figures.get(RATE[role], 0.0):.0f}" if role in RATE else "-",
            _key_figures(role, figures), str(proc.restarts),
        )
    return table


def latest_figures(monitor: RunMonitor) -> dict[tuple[str, str], dict[str, float]]:
    """Every role's latest Stats figures by (role, name): what ``deploy.status_line`` reads."""
    with monitor.lock:
        return {key: dict(stats.figures) for key, stats in monitor.stats.items()}


def learner_doing(monitor: RunMonitor) -> str:
    """'learner updating v0 -> v1: epoch 3/10, minibatch 5/128, 41%, about 4 min left' (its
    last stats' status: collecting, updating, checkpointing, waiting), or '' before any."""
    with monitor.lock:
        stats = monitor.stats.get(("learner", "learner"))
    return f"learner {stats.status}" if stats and stats.status else ""


def new_notes(monitor: RunMonitor, said: set[tuple[str, str, str]]) -> list[str]:
    """Notes in the roles' stats (a warning said once at start) not yet in ``said``: 'learner: ...'."""
    with monitor.lock:
        notes = [(role, name, note) for (role, name), stats in monitor.stats.items() for note in stats.notes]
    fresh = [n for n in notes if n not in said]
    said.update(fresh)
    return [f"{name}: {note}" for _, name, note in fresh]


def _key_figures(role: str, f: dict[str, float]) -> str:
    from deploy.status_line import mask_refusals

    if role == "actor":
        return (f"v{f.get(A.POLICY_VERSION, -1):.0f} eps {f.get(A.EPISODES, 0):.0f} "
                f"succ {f.get(A.SUCCESS_RATE, 0):.2f} {mask_refusals(f)}"
                f"paused {f.get(A.PAUSED_S, 0):.0f}s held {f.get(A.CHUNKS_HELD, 0):.0f}/"
                f"{f.get(A.CHUNKS_HELD_BOUND, 0):.0f}")
    if role == "learner":
        return (f"upd {f.get(L.UPDATE, 0):.0f} learn {f.get(L.LEARN_STEPS_PER_S, 0):.0f}/s "
                f"dropped {f.get(L.CHUNKS_DROPPED, 0):.0f} rejected {f.get(L.CHUNKS_REJECTED, 0):.0f}")
    if role == "inference":
        return (f"v{f.get(I.POLICY_VERSION, -1):.0f} actors a forward {f.get(I.BATCH_REQUESTS_MEAN, 0):.1f} "
                f"obs {f.get(I.BATCH_OBSERVATIONS_MEAN, 0):.1f} forward {f.get(I.FORWARD_MS_MEAN, 0):.1f} ms "
                f"p50 {f.get(I.LATENCY_P50_MS, 0):.1f} p95 {f.get(I.LATENCY_P95_MS, 0):.1f} ms "
                f"errors {f.get(I.ERRORS, 0):.0f}")
    return (f"batch {f.get(D.BATCH_MEAN, 0):.1f} p50 {f.get(D.LATENCY_P50_MS, 0):.1f} ms "
            f"p99 {f.get(D.LATENCY_P99_MS, 0):.1f} ms queue {f.get(D.QUEUE_DEPTH, 0):.0f} "
            f"errors {f.get(D.ERRORS, 0):.0f}")
