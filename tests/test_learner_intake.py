"""benchmarks/parts/learner_intake.py: a real learner fed by one synthetic producer at a low rate
takes in, counts and acknowledges every chunk sent (counts, not rates: no clock is raced),
and the JSON carries the figures and their provenance; the knee is read off rows correctly."""

from __future__ import annotations

import json

import pytest

from benchmarks.parts import learner_intake
from benchmarks.record import write_json

pytestmark = pytest.mark.timeout(120)

SMALL = [
    "learner.steps_per_update=64", "learner.minibatch_size=32", "learner.epochs=1", "learner.hidden=32",
    "learner.device='cpu'", "learner.stats_interval_s=0.2", "actors.chunk_steps=16", "actors.envs_per_actor=2",
    "env.max_steps=40",
]


def test_a_low_rate_is_taken_in_counted_and_acknowledged_whole(tmp_path):
    figures = learner_intake.measure(48, producers=1, rates=[160.0], window_s=2.0, warmup_s=1.0,
                                     overrides=SMALL, run_dir=str(tmp_path / "run"), drain_s=60.0)
    sent = figures["total_chunks_sent"]
    assert sent > 0
    assert figures["drained"] and figures["lost_chunks"] == 0
    assert figures["total_chunks_accepted"] == sent and figures["total_chunks_acked"] == sent
    assert figures["total_steps_accepted"] == figures["total_steps_sent"] == 16 * sent
    assert figures["chunks_rejected"] == 0 and figures["chunks_for_another_learner"] == 0
    assert figures["learner_changes"] == 0
    assert figures["updates"] >= 1  # stale-free chunks of the published version were trained on
    (row,) = figures["rates"]
    assert row["offered_steps_per_s"] == 160.0 and row["sent_chunks_per_s"] > 0
    for name in ("accepted_steps_per_s", "accepted_chunks_per_s", "trained_steps_per_s", "ack_latency_p50_ms",
                 "ack_latency_p95_ms", "throttled_fraction", "verdict"):
        assert name in row, name
    assert figures["settings"]["image_size"] == 48 and figures["settings"]["mode"] == "train"
    assert "intake limit" in learner_intake.table(figures)

    path = tmp_path / "intake.json"
    write_json(path, "learner_intake", figures)
    record = json.loads(path.read_text())
    assert record["benchmark"] == "learner_intake"
    assert {"date", "commit", "command", "machine", "load_average"} <= set(record["provenance"])
    assert record["figures"]["total_chunks_sent"] == sent and len(record["figures"]["rates"]) == 1


def _row(offered, accepted, sent=None, throttled=0.0):
    row = {"offered_steps_per_s": offered, "accepted_steps_per_s": accepted,
           "sent_steps_per_s": offered if sent is None else sent, "throttled_fraction": throttled}
    row["verdict"] = learner_intake.verdict(row, 0.05)
    return row


def test_the_knee_is_the_first_rate_accepted_short_and_says_why():
    rows = [_row(1000, 990), _row(2000, 1990), _row(4000, 2500, throttled=0.4), _row(8000, 2600, throttled=0.7)]
    assert [r["verdict"] for r in rows] == ["ok", "ok", "throttled", "throttled"]
    assert learner_intake.knee(rows, 0.05) == {"knee_offered_steps_per_s": 4000, "knee_reason": "throttled",
                                                "intake_limit_steps_per_s": 2600}
    short = [_row(1000, 1000), _row(2000, 1500, sent=1500)]
    assert learner_intake.knee(short, 0.05)["knee_reason"] == "producers short"
    assert learner_intake.knee(rows[:2], 0.05)["knee_offered_steps_per_s"] is None


def test_window_figures_count_only_what_falls_inside_the_window():
    events = [{"sends": [(9.5, 64), (10.5, 64), (11.5, 64), (12.5, 64)], "acks": [(10.6, 0.010), (11.6, 0.030)],
               "pauses": [(11.0, 11.5), (12.9, 14.0)]}]
    stats = [(9.9, {"steps_received": 0, "chunks_received": 0, "env_steps": 0, "update": 0}),
             (10.1, {"steps_received": 64, "chunks_received": 1, "env_steps": 0, "update": 0}),
             (11.9, {"steps_received": 192, "chunks_received": 3, "env_steps": 128, "update": 1}),
             (13.5, {"steps_received": 256, "chunks_received": 4, "env_steps": 128, "update": 1})]
    row = learner_intake.window_figures(128.0, 10.0, 12.0, events, stats, chunk_steps=64)
    assert row["sent_chunks_per_s"] == 1.0 and row["sent_steps_per_s"] == 64.0
    assert row["acked_chunks_per_s"] == 1.0 and row["ack_latency_max_ms"] == pytest.approx(30.0)
    assert row["throttled_fraction"] == pytest.approx(0.25)
    assert row["stats_span_s"] == pytest.approx(1.8)
    assert row["accepted_steps_per_s"] == pytest.approx(128 / 1.8) and row["updates"] == 1
    assert row["accepted_chunks_per_s"] == pytest.approx(2 / 1.8) == row["taken_chunks_per_s"]
