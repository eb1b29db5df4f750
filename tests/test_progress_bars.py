"""Progress bars of the commands that take minutes (issue 35, item 3): on a terminal only.

Each command runs with its output not a terminal (pipes, as a log or another program reads
it) and must print no bar: no bar glyphs, no cursor escapes, no carriage returns. With
``--json`` its stdout must be JSON alone, even at a terminal. ``gcrl demo``, ``export`` and
``recover`` run for real on tiny inputs; ``eval`` and ``experiment`` run their command with
the work they drive faked (their real runs are tests/test_eval_report.py's), so the bar's
wiring is what is checked, at a terminal and off it.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from rich.console import Console

from deploy.cli import main as gcrl
from protocol.progress import bars_wanted, progress_bar, track

ROOT = Path(__file__).resolve().parents[1]
BAR_MARKS = ("━", "\x1b[", "\r")
pytestmark = pytest.mark.timeout(300)


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def no_bar(text: str) -> bool:
    return not any(mark in text for mark in BAR_MARKS)


def gcrl_piped(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "COLUMNS": "120"}
    done = subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=240, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def test_bars_only_for_a_person_at_a_terminal():
    assert bars_wanted(streams=(Terminal(), Terminal()))
    assert not bars_wanted(json_output=True, streams=(Terminal(), Terminal()))
    assert not bars_wanted(streams=(io.StringIO(), Terminal())) and not bars_wanted(streams=(Terminal(), io.StringIO()))


def test_a_bar_at_a_terminal_shows_done_of_total_and_the_time_left():
    screen = io.StringIO()
    console = Console(file=screen, force_terminal=True, width=150)
    with progress_bar("eval: episodes", 4, True, console=console) as bar:
        for _ in range(3):
            bar.advance()
    drawn = screen.getvalue()
    assert "eval: episodes" in drawn and "3/4" in drawn and "left" in drawn and "━" in drawn, drawn
    with progress_bar("off", 4, False) as bar:
        bar.advance()  # does nothing, prints nothing
    assert not bar.on
    assert list(track(range(3), "off", 3, False)) == [0, 1, 2]


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """A rollout archive of one short scripted episode (what `gcrl demo --archive` writes)."""
    root = tmp_path_factory.mktemp("bars")
    done = gcrl_piped("demo", "--episodes", "1", "--image-size", "32", "--max-steps", "6", "--n-objects", "1",
                      "--archive", str(root / "run"))
    assert no_bar(done.stdout + done.stderr)
    return root / "run"


def test_demo_prints_no_bar_when_not_a_terminal(tmp_path):
    done = gcrl_piped("demo", "--episodes", "2", "--image-size", "32", "--max-steps", "6", "--n-objects", "1",
                      "--out", str(tmp_path / "demo"))
    assert no_bar(done.stdout + done.stderr), done.stdout + done.stderr
    assert "episode 1:" in done.stdout and "success " in done.stdout


def test_export_prints_no_bar_when_not_a_terminal(archive, tmp_path):
    done = gcrl_piped("export", str(archive), "--episode", "0", "--out", str(tmp_path / "ep.png"))
    assert no_bar(done.stdout + done.stderr) and "wrote" in done.stdout, done.stdout + done.stderr
    pytest.importorskip("minari")
    done = gcrl_piped("export", str(archive), "--format", "minari", "--out", str(tmp_path / "ds"))
    assert no_bar(done.stdout + done.stderr) and "wrote minari dataset" in done.stdout, done.stdout + done.stderr


def test_recover_prints_no_bar_when_not_a_terminal(archive, tmp_path):
    source = sorted((archive / "rollouts").rglob("*.mcap"))[0]
    cut = tmp_path / "cut.mcap"
    shutil.copy(source, cut)
    with open(cut, "r+b") as f:
        f.truncate(cut.stat().st_size * 2 // 3)
    done = gcrl_piped("recover", str(cut), "--out", str(tmp_path / "whole.mcap"))
    assert no_bar(done.stdout + done.stderr) and "recovered" in done.stdout, done.stdout + done.stderr


# --- eval and experiment: the command with its work faked ---------------------------------
RESULT = {"touched": {"rate": 0.5}, "success": {"rate": 0.25}, "episodes": 3, "episode_list": []}


@pytest.fixture
def fake_evaluate(monkeypatch):
    import deploy.evaluate

    def evaluate(*args, progress=None, counted=None, **kwargs):
        for done in (1, 2, 3):
            if counted is not None:
                counted(done)
        if progress is not None:
            progress("eval: 3/3 episodes (1 s)")
        return dict(RESULT)

    monkeypatch.setattr(deploy.evaluate, "evaluate", evaluate)
    monkeypatch.setattr(deploy.evaluate, "format_result", lambda r: "success 0.25")


def on(monkeypatch, stream: str) -> Terminal:
    screen = Terminal()
    monkeypatch.setattr(sys, stream, screen)
    return screen


def test_eval_json_is_clean_even_at_a_terminal_and_its_bar_shows_there(fake_evaluate, monkeypatch, capsys):
    assert gcrl(["eval", "some/run", "--episodes", "3", "--json"]) == 0
    captured = capsys.readouterr()  # not a terminal: no bar, the 10 s line on stderr
    assert json.loads(captured.out) == {k: v for k, v in RESULT.items() if k != "episode_list"}
    assert no_bar(captured.out + captured.err)

    out, err = on(monkeypatch, "stdout"), on(monkeypatch, "stderr")
    assert gcrl(["eval", "some/run", "--episodes", "3", "--json"]) == 0
    assert json.loads(out.getvalue())["episodes"] == 3 and no_bar(out.getvalue() + err.getvalue())
    assert gcrl(["eval", "some/run", "--episodes", "3"]) == 0  # a person, no --json: the bar
    assert "eval: episodes" in err.getvalue() and "3/3" in err.getvalue() and "━" in err.getvalue()


def grid_spec(tmp_path: Path) -> Path:
    (tmp_path / "tiny.toml").write_text("[env]\nimage_size = 36\n")
    spec = tmp_path / "spec.toml"
    spec.write_text(f"""
[experiment]
name = "bars"
base_config = "tiny.toml"
output_dir = "{tmp_path / 'out'}"
seeds = [0, 1]
[modes.onehot]
set = ["env.goal_mode='onehot'"]
[[eval]]
objects = "train"
n_objects = 2
mask_source = "trained"
episodes = 2
actors = 1
""")
    return spec


@pytest.fixture
def fake_grid(monkeypatch):
    """Launches that succeed at once; evaluations that write their result; no report."""
    import deploy.report
    from deploy.experiment import Runner

    def call(self, cmd, log_path):
        if "eval" in cmd:
            out = Path(cmd[cmd.index("--out") + 1])
            out.mkdir(parents=True, exist_ok=True)
            (out / "result.json").write_text(json.dumps(RESULT))
        return 0

    monkeypatch.setattr(Runner, "_call", call)
    monkeypatch.setattr(deploy.report, "make_report", lambda runs, out: None)


def test_experiment_prints_no_bar_off_a_terminal_and_one_with_the_time_left_on_it(fake_grid, tmp_path, monkeypatch,
                                                                                   capsys):
    first, second = tmp_path / "a", tmp_path / "b"
    first.mkdir(), second.mkdir()
    assert gcrl(["experiment", str(grid_spec(first))]) == 0
    captured = capsys.readouterr()
    assert "grid finished" in captured.out and no_bar(captured.out + captured.err), captured

    on(monkeypatch, "stdout")
    err = on(monkeypatch, "stderr")
    assert gcrl(["experiment", str(grid_spec(second))]) == 0
    drawn = err.getvalue()  # 2 runs and their 2 evaluations
    assert "experiment bars: runs and evaluations" in drawn and "4/4" in drawn and "━" in drawn, drawn
