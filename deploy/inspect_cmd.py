"""``gcrl inspect PATH``: what a rollout archive holds, episode by episode.

PATH is a run directory, its ``rollouts/`` directory or one ``.mcap`` file. The default
view is a summary of the files as MCAP sees them, as ``mcap info`` and ``ros2 bag info``
show it (size, duration, start and end, chunk compression, and per channel its message
count, schema and encoding: read from each file's summary section with the ``mcap``
reader, or from its chunks when a crash cut the file off before one was written), then of
the episodes (success by goal object and by number of objects, returns, lengths, policy
versions, mask age, detector latency); ``--episodes`` lists the episodes (the ``#`` column
is what ``gcrl export --episode`` takes); ``--json`` prints the same as JSON. Nothing is
cut to the terminal's width when the output goes to a pipe or a file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter, defaultdict
from datetime import datetime, timezone
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="a run directory, its rollouts/ directory, or an .mcap file")
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    parser.add_argument("--episodes", action="store_true", help="list the episodes with their summaries")
    parser.add_argument("--ledger", action="store_true",
                        help="reconcile the run's chunk ledger (where every trajectory chunk went) instead")
    parser.add_argument("--goal", default=None, help="only episodes with this goal object (its name or prompt)")
    outcome = parser.add_mutually_exclusive_group()
    outcome.add_argument("--success", action="store_true", help="only successful episodes")
    outcome.add_argument("--failure", action="store_true", help="only failed episodes")
    parser.add_argument("--policy-version", type=_versions, action="extend", default=None, metavar="V[,V...]",
                        help="only episodes acted on (in part) by one of these policy versions "
                             "(repeatable, or comma-separated: --policy-version 3,4)")


def _versions(text: str) -> list[int]:
    """``"3"`` or ``"3,4"`` -> [3] or [3, 4]: one option value, so it never takes the PATH after it."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a policy version (an integer, or integers joined by ',')") from None


def numbered_infos(path: str, reports: list | None = None) -> list:
    """Every episode, cut-off ones included, numbered as ``--episodes`` shows and export takes."""
    from protocol.archive.reader import read_infos

    return read_infos(path, include_incomplete=True, reports=reports)


def keep(info: Any, args: argparse.Namespace) -> bool:
    s = info.summary
    if args.goal is not None and (s is None or args.goal not in (s.goal, s.prompt)):
        return False
    if args.success and (s is None or not s.success):
        return False
    if args.failure and (s is None or s.success):
        return False
    if args.policy_version is not None:
        first, last = info.policy_versions
        if not any(first <= v <= last for v in args.policy_version):
            return False
    return True


def _rate(group: list) -> dict[str, float]:
    return {"episodes": len(group), "success_rate": sum(i.summary.success for i in group) / len(group)}


def summarise(rows: list[tuple[int, Any]], reports: list) -> dict[str, Any]:
    done = [info for _, info in rows if info.summary is not None]
    by_goal, by_n = defaultdict(list), defaultdict(list)
    for info in done:
        by_goal[info.summary.goal].append(info)
        by_n[info.summary.n_objects].append(info)
    latencies = [i.mean_detector_latency_ms for i in done if i.mean_detector_latency_ms >= 0]
    versions = sorted({v for i in done for v in i.policy_versions if v >= 0})
    mean = (lambda xs: sum(xs) / len(xs) if xs else None)  # noqa: E731
    return {
        "files": len(reports),
        "files_cut_off": sum(r.cut_off for r in reports),
        "episodes": len(done),
        "episodes_cut_off": len(rows) - len(done),
        "steps": sum(i.steps for _, i in rows),
        "success_rate": mean([float(i.summary.success) for i in done]),
        "mean_return": mean([i.summary.episode_return for i in done]),
        "mean_length": mean([float(i.summary.length) for i in done]),
        "policy_version_min": versions[0] if versions else None,
        "policy_version_max": versions[-1] if versions else None,
        "mean_mask_age": mean([i.mean_mask_age for i in done]),
        "mean_detector_latency_ms": mean(latencies),
        "mask_refusals": dict(sorted(sum((Counter(i.mask_refusals) for _, i in rows), Counter()).items())),
        "by_goal": {g: _rate(v) for g, v in sorted(by_goal.items())},
        "by_n_objects": {str(n): _rate(v) for n, v in sorted(by_n.items())},
        "run_ids": sorted({r.metadata.get("run_id", "?") for r in reports}),
    }


def _file_summary(path: str) -> dict[str, Any]:
    """One file as MCAP sees it: from its summary section (the ``mcap`` reader's), or, for a
    file a crash cut off before it had one, from its chunks as far as they are whole."""
    from mcap.exceptions import McapError
    from mcap.reader import StreamReader, breakup_chunk, make_reader
    from mcap.records import Channel, Chunk, Header, Message, Schema

    out: dict[str, Any] = {"path": path, "bytes": os.path.getsize(path), "library": "", "profile": "",
                           "from_summary_section": False}
    compression: dict[str, list[int]] = defaultdict(lambda: [0, 0, 0])  # chunks, compressed, uncompressed
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    counts: Counter = Counter()
    start = end = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        out["library"], out["profile"] = header.library, header.profile
        try:
            summary = reader.get_summary()
        except (McapError, ValueError, EOFError):
            summary = None
        if summary is not None and summary.statistics is not None:
            out["from_summary_section"] = True
            stats = summary.statistics
            schemas, channels = dict(summary.schemas), dict(summary.channels)
            counts.update(stats.channel_message_counts)
            if stats.message_count:
                start, end = stats.message_start_time, stats.message_end_time
            for index in summary.chunk_indexes:
                tally = compression[index.compression or "none"]
                tally[0] += 1
                tally[1] += index.compressed_size
                tally[2] += index.uncompressed_size
        else:
            f.seek(0)
            records = StreamReader(f, emit_chunks=True, record_size_limit=max(out["bytes"], 1)).records

            def take(record: Any) -> None:
                nonlocal start, end
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    counts[record.channel_id] += 1
                    start = record.log_time if start is None else min(start, record.log_time)
                    end = record.log_time if end is None else max(end, record.log_time)

            while True:
                try:
                    record = next(records)
                except Exception:  # the cut (or the end): what came before is counted
                    break
                if isinstance(record, Header):
                    continue
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record)
                    except Exception:  # a chunk the cut went through
                        break
                    tally = compression[record.compression or "none"]
                    tally[0] += 1
                    tally[1] += len(record.data)
                    tally[2] += record.uncompressed_size
                    for r in inner:
                        take(r)
                else:
                    take(record)
    rows = []
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        rows.append({"topic": channel.topic, "messages": counts.get(cid, 0),
                     "schema": schema.name if schema is not None else "",
                     "schema_encoding": schema.encoding if schema is not None else "",
                     "encoding": channel.message_encoding})
    out.update(messages=sum(counts.values()), start_ns=start, end_ns=end,
               compression={k: {"chunks": v[0], "compressed_bytes": v[1], "uncompressed_bytes": v[2]}
                            for k, v in sorted(compression.items())},
               channels=rows)
    return out


def mcap_summary(paths: list[str]) -> dict[str, Any]:
    """The files together, as ``mcap info`` shows one: bytes on disk, messages, duration,
    start and end, chunk compression, and per channel (topic, schema, encoding) its count."""
    files = [_file_summary(p) for p in paths]
    starts = [f["start_ns"] for f in files if f["start_ns"] is not None]
    ends = [f["end_ns"] for f in files if f["end_ns"] is not None]
    compression: dict[str, dict[str, int]] = {}
    for f in files:
        for kind, tally in f["compression"].items():
            total = compression.setdefault(kind, {"chunks": 0, "compressed_bytes": 0, "uncompressed_bytes": 0})
            for key, n in tally.items():
                total[key] += n
    channels: dict[tuple[str, str, str, str], int] = defaultdict(int)
    for f in files:
        for c in f["channels"]:
            channels[(c["topic"], c["schema"], c["schema_encoding"], c["encoding"])] += c["messages"]
    start, end = (min(starts), max(ends)) if starts else (None, None)
    return {
        "files": len(files),
        "bytes": sum(f["bytes"] for f in files),
        "messages": sum(f["messages"] for f in files),
        "start_ns": start, "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None else None,
        "library": sorted({f["library"] for f in files}),
        "profile": sorted({f["profile"] for f in files}),
        "compression": dict(sorted(compression.items())),
        "channels": [{"topic": t, "messages": n, "schema": s, "schema_encoding": se, "encoding": e}
                     for (t, s, se, e), n in sorted(channels.items())],
        "per_file": files,
    }


def _bytes(n: int) -> str:
    size, unit = float(n), "B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if size < 1024 or unit == "TiB":
            break
        size /= 1024
    return f"{n} B" if unit == "B" else f"{size:.2f} {unit} ({n} B)"


def _time(ns: int | None) -> str:
    if ns is None:
        return "-"
    when = datetime.fromtimestamp(ns // 1_000_000_000, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    return f"{when}.{ns % 1_000_000_000:09d} UTC ({ns // 1_000_000_000}.{ns % 1_000_000_000:09d})"


def mcap_lines(m: dict[str, Any], reports: list) -> list[str]:
    """``mcap_summary`` as plain lines (``mcap info``'s layout): never cut to a width."""
    cut = sum(r.cut_off for r in reports)
    lines = [
        f"files:       {m['files']}" + (f" ({cut} cut off: counted from their whole chunks)" if cut else ""),
        f"library:     {', '.join(m['library']) or '-'}",
        f"profile:     {', '.join(p or '(none)' for p in m['profile']) or '-'}",
        f"size:        {_bytes(m['bytes'])} on disk",
        f"messages:    {m['messages']}",
        f"duration:    {'-' if m['duration_s'] is None else format(m['duration_s'], '.9f') + ' s'}",
        f"start:       {_time(m['start_ns'])}",
        f"end:         {_time(m['end_ns'])}",
        "compression:",
    ]
    for kind, t in m["compression"].items():
        ratio = f" ({100 * (1 - t['compressed_bytes'] / t['uncompressed_bytes']):.1f}% smaller)" \
            if t["uncompressed_bytes"] else ""
        lines.append(f"    {kind}: {t['chunks']} chunks, {_bytes(t['uncompressed_bytes'])} -> "
                     f"{_bytes(t['compressed_bytes'])}{ratio}")
    lines.append(f"channels:    {len(m['channels'])}")
    width = max((len(c["topic"]) for c in m["channels"]), default=0)
    count_width = max((len(str(c["messages"])) for c in m["channels"]), default=0)
    for c in m["channels"]:
        hz = ""
        if m["duration_s"]:
            hz = f" ({c['messages'] / m['duration_s']:.2f} Hz)"
        lines.append(f"    {c['topic']:<{width}}  {c['messages']:>{count_width}} msgs{hz} : "
                     f"{c['schema'] or '(no schema)'} [{c['encoding']}]")
    return lines


def episode_row(index: int, info: Any) -> dict[str, Any]:
    s = info.summary
    return {
        "index": index, "file": info.path, "actor": info.actor_id, "env": info.env_id, "episode": info.episode,
        "complete": s is not None, "steps": info.steps, "goal": s.goal if s else None,
        "prompt": s.prompt if s else None, "objects": s.objects if s else None,
        "n_objects": s.n_objects if s else None, "return": s.episode_return if s else info.episode_return,
        "success": s.success if s else None, "seed": s.seed if s else None,
        "policy_versions": list(info.policy_versions), "mean_mask_age": info.mean_mask_age,
        "mean_detector_latency_ms": info.mean_detector_latency_ms, "eval": s.eval if s else None,
        "mask_refusals": dict(info.mask_refusals),
    }


def _fmt(x: Any, digits: int = 2) -> str:
    return "-" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def print_tables(summary: dict[str, Any], rows: list[dict[str, Any]] | None) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:  # a pipe or a file: no width to fit, so no cell is cut short
        console = Console(width=100_000)
    head = Table(title=f"rollout archive: run {', '.join(summary['run_ids'])}", show_header=False)
    for key in ("files", "files_cut_off", "episodes", "episodes_cut_off", "steps", "success_rate", "mean_return",
                "mean_length", "mean_mask_age", "mean_detector_latency_ms"):
        head.add_row(key.replace("_", " "), _fmt(summary[key], 3))
    head.add_row("policy versions", f"{_fmt(summary['policy_version_min'])} .. {_fmt(summary['policy_version_max'])}")
    refusals = summary["mask_refusals"]
    head.add_row("mask refusals", ", ".join(f"{kind} {n}" for kind, n in refusals.items()) if refusals else "0")
    console.print(head)
    for title, key in (("by goal object", "by_goal"), ("by number of objects", "by_n_objects")):
        table = Table(title=title)
        for col in ("group", "episodes", "success rate"):
            table.add_column(col)
        for group, stats in summary[key].items():
            table.add_row(group, str(stats["episodes"]), f"{stats['success_rate']:.3f}")
        console.print(table)
    if rows is not None:
        table = Table(title="episodes")
        table.caption = "a/e/ep: actor/env/episode; n: objects on the table; pv: policy versions"
        for col in ("#", "a/e/ep", "steps", "goal", "n", "return", "outcome", "seed", "pv", "mask age"):
            table.add_column(col, no_wrap=True, min_width=len(col))
        for r in rows:
            outcome = "cut off" if not r["complete"] else ("success" if r["success"] else "failure")
            first, last = r["policy_versions"]
            table.add_row(str(r["index"]), f"{r['actor']}/{r['env']}/{r['episode']}", str(r["steps"]),
                          _fmt(r["goal"]), _fmt(r["n_objects"]), f"{r['return']:.1f}", outcome, _fmt(r["seed"]),
                          f"{first}..{last}", f"{r['mean_mask_age']:.1f}")
        console.print(table)


def run(args: argparse.Namespace) -> int:
    from protocol.archive.reader import ArchiveError

    if args.ledger:
        return ledger_report(args)
    reports: list = []
    try:
        infos = numbered_infos(args.path, reports)
    except ArchiveError as exc:
        print(f"gcrl inspect: error: {exc}", file=sys.stderr)
        return 2
    if args.goal is not None:
        goals = {name for info in infos if info.summary is not None
                 for name in (info.summary.goal, info.summary.prompt)}
        if args.goal not in goals:
            there = sorted({info.summary.goal for info in infos if info.summary is not None})
            print(f"gcrl inspect: error: no episode in {args.path} has the goal {args.goal!r}; the goals there: "
                  f"{', '.join(there) if there else 'none (no finished episode)'}", file=sys.stderr)
            return 2
    rows = [(i, info) for i, info in enumerate(infos) if keep(info, args)]
    summary = summarise(rows, reports)
    files = mcap_summary([r.path for r in reports])
    listing = [episode_row(i, info) for i, info in rows] if args.episodes else None
    if args.json:
        out = dict(summary, mcap=files)
        if listing is not None:
            out["episodes_list"] = listing
        print(json.dumps(out, indent=2))
    else:
        print("\n".join(mcap_lines(files, reports)))
        print()
        print_tables(summary, listing)
        from deploy.foxglove_layout import open_hint

        print(open_hint(args.path))
    return 0


def ledger_report(args: argparse.Namespace) -> int:
    """``gcrl inspect RUN_DIR --ledger``: the chunk ledger's equations and checks; exit 1 when it does not reconcile."""
    from deploy.ledger import describe, reconcile

    try:
        result = reconcile(args.path)
    except FileNotFoundError as exc:
        print(f"gcrl inspect: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2) if args.json else describe(result))
    return 0 if result["holds"] else 1
