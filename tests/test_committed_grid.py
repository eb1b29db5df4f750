"""The committed CPU grid (results/cpu_grid/) is made from its committed raw files: the report
that ``gcrl report results/cpu_grid/runs`` writes now is the one in the repository."""

from __future__ import annotations

import json
import os
from pathlib import Path

from deploy.report import make_report

ROOT = Path(__file__).resolve().parents[1]
GRID = Path("results/cpu_grid")


def test_the_grid_report_is_made_again_from_its_raw_files(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the report names runs by the path it was given, relative here
    runs = sorted(p.name for p in (GRID / "runs").iterdir())
    assert len(runs) == 12, runs
    for run in runs:
        assert (GRID / "runs" / run / "metrics.csv").is_file() and (GRID / "runs" / run / "config.toml").is_file()
        assert list((GRID / "runs" / run).glob("eval/*/result.json")), f"{run} has no evaluation"
    summary = make_report([GRID / "runs"], tmp_path)
    committed = json.loads((GRID / "report.json").read_text())
    for table in ("table1", "table2", "curves"):  # as JSON text: NaN (one seed's standard error) equals itself
        assert json.dumps(summary[table], sort_keys=True) == json.dumps(committed[table], sort_keys=True), table
    assert (tmp_path / "README.md").read_text() == (GRID / "README.md").read_text()
    assert os.path.getsize(GRID / "curves.png") > 10_000
