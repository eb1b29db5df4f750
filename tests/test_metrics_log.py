"""learner.metrics.MetricsLog: one metrics.csv row per update, kept across a resume, with
columns that appear late, and appended rather than rewritten (a rewrite per update made a
long run's learner slower by the hour)."""

from __future__ import annotations

import math
from pathlib import Path

from learner.metrics import MetricsLog
from protocol.metrics_csv import read_metrics


def test_rows_survive_a_resume_and_late_columns_are_filled_with_nan(tmp_path: Path, monkeypatch) -> None:
    log = MetricsLog(tmp_path, tensorboard=False)
    rewrites = []
    original = MetricsLog._write_csv
    monkeypatch.setattr(MetricsLog, "_write_csv", lambda self: (rewrites.append(len(self.rows)), original(self)))
    for update in range(1, 201):
        row = {"update": update, "env_steps": 128 * update}
        if update >= 150:
            row["success_rate/apple"] = 0.5  # a goal's first episode comes late
        log.log(row)
    assert rewrites == [1, 150], "the file is rewritten only when a column is new"

    resumed = MetricsLog(tmp_path, tensorboard=False)  # a restarted learner continues the file
    resumed.log({"update": 201, "env_steps": 128 * 201, "success_rate/apple": 1.0})
    rows = read_metrics(tmp_path / "metrics.csv")
    assert [r["update"] for r in rows] == list(range(1, 202))
    assert math.isnan(rows[148]["success_rate/apple"]) and rows[149]["success_rate/apple"] == 0.5
    assert rows[-1]["success_rate/apple"] == 1.0
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 202  # header + 201 rows
