"""``gcrl recover FILE [--out OUT]``: rebuild an MCAP file cut off by a crash into a finished one.

Every record in the file's complete chunks is copied into a new, properly finished MCAP
file (summary, indexes, footer). Without ``--out`` the file is replaced in place and the
cut-off original kept beside it as ``FILE.cutoff`` (a name the archive reader ignores).
"""

from __future__ import annotations

import argparse
import os
import struct
import sys
from pathlib import Path
from typing import Any


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the .mcap file to rebuild")
    parser.add_argument("--out", default=None, help="write the rebuilt file here (default: replace FILE in place)")


def recover_file(src: Path, dst: Path, on_bytes: Any = None) -> dict[str, object]:
    """Copy every readable record of ``src`` into a finished MCAP file at ``dst``;
    ``on_bytes(read, messages)``: how far into ``src``, and the messages copied so far (a
    progress bar: a cut-off file has no summary to say how many messages it holds)."""
    from mcap.exceptions import EndOfFile, McapError
    from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    from protocol.archive.reader import ArchiveError

    counts: dict[str, Any] = {"messages": 0, "metadata": 0, "attachments": 0, "finished_before": False,
                              "stopped_by": ""}
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    size = src.stat().st_size
    with open(src, "rb") as stream, open(dst, "wb") as out:
        writer: Writer | None = None
        records = StreamReader(stream, validate_crcs=True, record_size_limit=max(size, 1)).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except EndOfFile:
                counts["stopped_by"] = "end of file inside a record (cut off)"
                break
            except (McapError, ValueError, struct.error, RuntimeError, UnicodeDecodeError, MemoryError) as exc:
                if writer is None:
                    raise ArchiveError(f"{src}: not a readable MCAP file ({exc})") from None
                counts["stopped_by"] = f"damaged record ({type(exc).__name__}: {exc})"
                break
            if isinstance(record, Header):
                writer = Writer(out, compression=CompressionType.LZ4)
                writer.start(profile=record.profile, library=record.library)
                continue
            if writer is None:
                raise ArchiveError(f"{src}: not an MCAP file (no header record)")
            if isinstance(record, Schema) and record.id not in schema_ids:
                schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.id not in channel_ids:
                channel_ids[record.id] = writer.register_channel(
                    record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                   record.publish_time, record.sequence)
                counts["messages"] += 1
                if on_bytes is not None and counts["messages"] % 64 == 0:
                    on_bytes(stream.tell(), counts["messages"])
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                counts["metadata"] += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                      record.data)
                counts["attachments"] += 1
            elif isinstance(record, Footer):
                counts["finished_before"] = True
        if writer is None:
            raise ArchiveError(f"{src}: empty, or not an MCAP file")
        writer.finish()
    return counts


def run(args: argparse.Namespace) -> int:
    from protocol.archive.reader import ArchiveError

    src = Path(args.file)
    if not src.is_file():
        print(f"gcrl recover: error: {src}: no such file", file=sys.stderr)
        return 2
    from protocol.progress import bars_wanted, progress_bar

    dst = Path(args.out) if args.out else src.with_name(src.name + ".recovering")
    try:
        with progress_bar(f"recover {src.name}: MB read", round(src.stat().st_size / 1e6, 1), bars_wanted()) as bar:
            counts = recover_file(src, dst, on_bytes=lambda read, messages: bar.update(
                round(read / 1e6, 1), note=f"{messages:,} messages"))
    except ArchiveError as exc:
        dst.unlink(missing_ok=True)
        print(f"gcrl recover: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"gcrl recover: error: {exc}", file=sys.stderr)
        return 2
    if not args.out:
        backup = src.with_name(src.name + ".cutoff")
        os.replace(src, backup)
        os.replace(dst, src)
        dst = src
        print(f"original kept as {backup}")
    state = "was already finished" if counts["finished_before"] else f"stopped at: {counts['stopped_by'] or 'end'}"
    print(f"recovered {counts['messages']} messages, {counts['metadata']} metadata records into {dst} ({state})")
    return 0
