"""The README's "## Measured here" table is the one benchmarks/reports/readme_table.py renders from the
committed benchmark files: a number edited by hand, or a file changed without ``--write``, fails.
The rendering itself is checked on fake files in a temporary results tree."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.reports.readme_table import (
    BEGIN,
    END,
    ROWS,
    MissingFiles,
    num,
    render,
    replaced,
    section,
)

ROOT = Path(__file__).resolve().parents[1]
FILES = sorted({path for _, _, path, _ in ROWS})


class Keys(dict):
    """Figures that hold whatever key a row asks for: a distinct number each (the soak's
    "summary", "steadiness" and "cpu_steadiness", the cut-link run's "load": more Keys; its
    "roles": one role's Keys; the malloc benchmark's "medians": both sides' Keys)."""

    def __missing__(self, key):
        if key in ("summary", "steadiness", "cpu_steadiness", "load"):
            self[key] = Keys()
        elif key == "roles":
            self[key] = {"actor0": Keys()}
        elif key == "medians":
            self[key] = {"glibc_defaults": Keys(), "kept": Keys()}
        else:
            self[key] = float(len(self) + 2)
        return self[key]


def write_record(root: Path, path: str, figures: dict) -> None:
    provenance = {"date": "2026-01-02T03:04:05+00:00", "commit": "abcdef0123456789", "dirty": False,
                  "command": "python fake.py", "machine": {"host": "test", "cpu_count": 2}, "load_average": [0, 0, 0]}
    (root / path).parent.mkdir(parents=True, exist_ok=True)
    (root / path).write_text(json.dumps({"benchmark": "fake", "provenance": provenance, "figures": figures}))


@pytest.fixture
def results(tmp_path: Path) -> Path:
    """A results tree with one fake file per file the table names."""
    for path in FILES:
        figures = Keys()
        for _, _, row_path, figure in ROWS:
            if row_path == path:
                figure(figures)
        write_record(tmp_path, path, figures)
    return tmp_path


OLD_README = """# project

## Measured here

On this machine, shared with other jobs.

| what | command | figure |
|---|---|---|
| old row | `old.py` | 1.23x |

## Layout

text
"""


def test_render_gives_a_row_per_entry_naming_its_file_date_and_commit(results):
    lines = render(results).splitlines()
    assert len(lines) == 2 + len(ROWS)
    assert "`results/benchmarks/env_speed.json` (2026-01-02, abcdef0) |" in lines[2]
    assert all(line.count(" | ") == 3 for line in [lines[0], *lines[2:]])  # no figure breaks a cell


def test_write_replaces_the_old_table_keeps_the_paragraph_and_round_trips(results):
    table = render(results)
    readme = replaced(OLD_README, table)
    assert "old row" not in readme and "On this machine, shared with other jobs." in readme
    assert readme.index("On this machine") < readme.index(BEGIN) < readme.index(END) < readme.index("## Layout")
    assert section(readme) == table
    assert replaced(readme, table) == readme  # a second write changes nothing
    assert section(OLD_README) is None


def test_a_number_edited_by_hand_is_detected(results):
    table = render(results)
    readme = replaced(OLD_README, table)
    row = table.splitlines()[2]
    figure = row.split(" | ")[2]
    edited = re.sub(r"\d", lambda m: str((int(m.group()) + 1) % 10), figure, count=1)
    assert edited != figure
    assert section(readme.replace(figure, edited)) != render(results)


def test_a_file_changed_without_write_is_detected(results):
    readme = replaced(OLD_README, render(results))
    path = results / "results/benchmarks/ppo_update.json"
    record = json.loads(path.read_text())
    record["figures"]["ratio_ours_over_sb3"] = 9.87
    path.write_text(json.dumps(record))
    assert "9.87x" in render(results)
    assert section(readme) != render(results)


def test_a_missing_file_is_an_error_naming_it_and_its_command(results):
    (results / "results/benchmarks/archive_overhead.json").unlink()
    with pytest.raises(MissingFiles, match=r"results/benchmarks/archive_overhead\.json.*archive_overhead --json"):
        render(results)
    done = subprocess.run([sys.executable, "-m", "benchmarks.reports.readme_table", "--results-root", str(results)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and done.stdout == ""
    assert "missing results/benchmarks/archive_overhead.json" in done.stderr
    assert "python -m benchmarks.parts.archive_overhead --json results/benchmarks/archive_overhead.json" in done.stderr


def test_numbers_are_rounded_without_scientific_notation():
    assert [num(x) for x in (1428.7, 347.2, 81.73, 10.6, 8.4, 5.2158)] == ["1429", "347", "81.7", "10.6", "8.4", "5.22"]


README = (ROOT / "results/README.md").read_text()
NO_MARKERS = ("results/README.md has no measured-here markers yet: run `python -m benchmarks.reports.readme_table --write`"
              " once every file the table names is committed")


@pytest.mark.skipif(section(README) is None, reason=NO_MARKERS)
def test_the_readme_table_is_the_one_the_committed_files_render():
    try:
        table = render(ROOT)
    except MissingFiles as e:
        pytest.fail(str(e))
    assert section(README) == table, "results/README.md's table differs from the files: run python -m benchmarks.reports.readme_table --write"


@pytest.mark.parametrize("path", FILES)
def test_every_file_the_table_names_has_provenance(path):
    file = ROOT / path
    if not file.is_file():
        if section(README) is None:
            pytest.skip(f"{path} not committed yet; {NO_MARKERS}")
        pytest.fail(f"{path} is named by the README's table but missing")
    provenance = json.loads(file.read_text())["provenance"]
    assert provenance["date"] and provenance["commit"] and provenance["machine"], path
