"""The committed grids (results/cpu_grid/, results/goal_image/) are made from their committed raw
files: the report that ``gcrl report results/<grid>/runs`` writes now is the one in the repository."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from deploy.report import make_report

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("grid, n_runs", [("results/cpu_grid", 12), ("results/goal_image", 7)])
def test_the_grid_report_is_made_again_from_its_raw_files(tmp_path, monkeypatch, grid, n_runs):
    monkeypatch.chdir(ROOT)  # the report names runs by the path it was given, relative here
    directory = Path(grid)
    runs = sorted(p.name for p in (directory / "runs").iterdir())
    assert len(runs) == n_runs, runs
    for run in runs:
        assert (directory / "runs" / run / "metrics.csv").is_file() and (directory / "runs" / run / "config.toml").is_file()
        assert list((directory / "runs" / run).glob("eval/*/result.json")), f"{run} has no evaluation"
    summary = make_report([directory / "runs"], tmp_path)
    committed = json.loads((directory / "report.json").read_text())
    for table in ("table1", "table2", "curves"):  # as JSON text: NaN (one seed's standard error) equals itself
        assert json.dumps(summary[table], sort_keys=True) == json.dumps(committed[table], sort_keys=True), table
    assert (tmp_path / "README.md").read_text() == (directory / "README.md").read_text()
    assert os.path.getsize(directory / "curves.png") > 10_000
