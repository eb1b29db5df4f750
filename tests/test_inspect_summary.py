"""``gcrl inspect RUN``: the files as MCAP sees them, as ``mcap info`` shows one (issue 30),
checked against the stock ``mcap`` reader's own summary of the files the tests write; and
its filters as a user types them."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader

from deploy.cli import main as gcrl
from protocol.config import ArchiveConfig
from tests.test_archive import write_archive

ROOT = Path(__file__).resolve().parent.parent


def stock_summary(files: list[Path]) -> dict:
    """What the stock reader's summary sections say, added over the files."""
    channels: Counter = Counter()
    schemas: dict[str, tuple[str, str]] = {}
    chunks: Counter = Counter()
    compressed: Counter = Counter()
    messages, starts, ends = 0, [], []
    for path in files:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        assert summary is not None and summary.statistics is not None
        stats = summary.statistics
        messages += stats.message_count
        starts.append(stats.message_start_time)
        ends.append(stats.message_end_time)
        for cid, n in stats.channel_message_counts.items():
            channel = summary.channels[cid]
            channels[channel.topic] += n
            schemas[channel.topic] = (summary.schemas[channel.schema_id].name, channel.message_encoding)
        for index in summary.chunk_indexes:
            chunks[index.compression or "none"] += 1
            compressed[index.compression or "none"] += index.compressed_size
    return {"messages": messages, "start": min(starts), "end": max(ends), "channels": channels,
            "schemas": schemas, "chunks": chunks, "compressed": compressed,
            "bytes": sum(p.stat().st_size for p in files)}


def test_inspect_summarises_the_files_as_the_mcap_reader_does(tmp_path, capsys) -> None:
    rollouts = tmp_path / "rollouts"
    write_archive(rollouts, ArchiveConfig(rotate_episodes=2, compression="zstd"), episodes=3, envs=2)
    files = sorted(rollouts.glob("*.mcap"))
    assert len(files) >= 2, "rotation: several files to add up"
    stock = stock_summary(files)

    assert gcrl(["inspect", str(tmp_path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["mcap"]
    assert m["files"] == len(files) and m["bytes"] == stock["bytes"]
    assert m["messages"] == stock["messages"] > 0
    assert (m["start_ns"], m["end_ns"]) == (stock["start"], stock["end"])
    assert m["duration_s"] == (stock["end"] - stock["start"]) / 1e9 > 0
    assert {c["topic"]: c["messages"] for c in m["channels"]} == dict(stock["channels"])
    assert {c["topic"]: (c["schema"], c["encoding"]) for c in m["channels"]} == stock["schemas"]
    assert {k: v["chunks"] for k, v in m["compression"].items()} == dict(stock["chunks"]) == {
        "zstd": sum(stock["chunks"].values())}
    assert {k: v["compressed_bytes"] for k, v in m["compression"].items()} == dict(stock["compressed"])
    assert all(f["from_summary_section"] for f in m["per_file"])
    assert {c["schema"] for c in m["channels"]} >= {"gcrl.StepRecord", "foxglove.Event"}


def test_the_text_summary_is_not_cut_to_a_width_when_piped(tmp_path) -> None:
    rollouts = tmp_path / "rollouts"
    write_archive(rollouts, ArchiveConfig(), episodes=2, envs=2)
    stock = stock_summary(sorted(rollouts.glob("*.mcap")))
    env = dict(os.environ, COLUMNS="30")  # a narrow terminal's width must not reach a pipe
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "inspect", str(tmp_path), "--episodes"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=120, check=True).stdout
    lines = out.splitlines()
    assert f"messages:    {stock['messages']}" in lines
    assert any(line.startswith("size:") and f"({stock['bytes']} B) on disk" in line for line in lines)
    assert any(line.startswith("duration:") and line.endswith(" s") for line in lines)
    assert any(line.startswith("start:") and "UTC" in line for line in lines)
    assert any(line.strip().startswith("lz4:") and "chunks" in line for line in lines)
    for topic, n in stock["channels"].items():
        schema, encoding = stock["schemas"][topic]
        assert any(line.split()[:2] == [topic, str(n)] and line.endswith(f": {schema} [{encoding}]")
                   for line in lines), (topic, out)
    assert "mean detector latency ms" in out and "…" not in out, "a table cell was cut short"


def test_a_cut_off_file_is_summarised_from_its_whole_chunks(tmp_path, capsys) -> None:
    write_archive(tmp_path / "whole", ArchiveConfig(), episodes=3, envs=1)
    (whole,) = (tmp_path / "whole").glob("*.mcap")
    cut = tmp_path / "cut" / "cut.mcap"
    cut.parent.mkdir()
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size * 2 // 3])
    assert gcrl(["inspect", str(cut), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["mcap"]
    assert not m["per_file"][0]["from_summary_section"]
    assert 0 < m["messages"] < stock_summary([whole])["messages"]
    assert m["compression"]["lz4"]["chunks"] >= 1
    assert gcrl(["inspect", str(cut)]) == 0
    assert "files:       1 (1 cut off" in capsys.readouterr().out


def test_policy_version_before_the_path_and_an_absent_goal(tmp_path, capsys) -> None:
    write_archive(tmp_path / "rollouts", ArchiveConfig(), episodes=3, envs=2)
    assert gcrl(["inspect", "--policy-version", "1", str(tmp_path), "--json", "--episodes"]) == 0
    rows = json.loads(capsys.readouterr().out)["episodes_list"]
    assert {r["episode"] for r in rows} == {1}
    assert gcrl(["inspect", "--policy-version", "0,2", str(tmp_path), "--json", "--episodes"]) == 0
    assert {r["episode"] for r in json.loads(capsys.readouterr().out)["episodes_list"]} == {0, 2}
    assert gcrl(["inspect", str(tmp_path), "--policy-version", "0", "--policy-version", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 4

    assert gcrl(["inspect", str(tmp_path), "--goal", "banana"]) == 2
    captured = capsys.readouterr()
    assert "has the goal 'banana'; the goals there: apple" in captured.err and captured.out == ""
    assert gcrl(["inspect", str(tmp_path), "--goal", "apple", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 6
