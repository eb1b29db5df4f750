"""The chunk ledger: what became of every trajectory chunk, written as it happened.

A chunk's identity, end to end, is ``(actor_id, sender_id, sequence)``: the actor slot, the
actor process that made it (``sender_id`` is new with every start of an actor, so it names
the incarnation) and its number among that process's chunks. Resends keep the identity.

Each process appends the fate of the chunks it handles to a file of its own under
``<run dir>/ledger/``, one line per event (``time,event,actor,sender,sequence[,version]``):

* an actor process (``actor<k>-<sender_id>.csv``): ``sent`` (numbered and sent the first
  time), ``done`` (forgotten: the learner said it is trained on, stale or a duplicate),
  ``given_up`` (written off: held too long for a learner that did not train on it);
* a learner process (``learner-<learner_id>.csv``): ``received`` (taken in the first time
  by this learner), ``duplicate`` (one it, or the run before its checkpoint, had settled
  already), ``used`` (went into an update; ``version`` is the policy version that update
  made), ``stale`` (dropped whole: every sample too old); and first of all one ``started``
  line (no chunk: actor -1; ``version`` is the version it resumed at, 0 if none). A learner
  killed after an update but before its next checkpoint takes that update with it: its
  successor resumes at the checkpoint's version, and the uses above it are *rolled back*:
  a chunk used again after such a use (resent, as it was never acknowledged) is not one
  trained on twice, and the reconciler counts it apart.

Every write is one ``os.write`` to a file opened with ``O_APPEND``: a process killed with
SIGKILL keeps every line it wrote, since the kernel holds them, not a buffer of ours. That
is what lets ``deploy/ledger.py`` reconcile a run whose learner was killed mid-batch,
where the counts in the dead learner's last Stats (a second old) could not.
"""

from __future__ import annotations

import csv
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

LEDGER_DIR = "ledger"
ACTOR_EVENTS = ("sent", "done", "given_up")
LEARNER_EVENTS = ("started", "received", "duplicate", "used", "stale")
NO_CHUNK = -1  # the actor field of a line about the process, not a chunk


@dataclass(frozen=True)
class Entry:
    time: float
    event: str
    actor: int
    sender: str
    sequence: int
    version: int | None = None  # on "used" and "started" lines; None in ledgers written before it

    @property
    def identity(self) -> tuple[int, str, int]:
        return self.actor, self.sender, self.sequence


class LedgerWriter:
    """Appends one process's ledger lines; ``None`` of a run without a directory writes nothing."""

    def __init__(self, run_dir: str | os.PathLike[str], file_name: str, events: tuple[str, ...]) -> None:
        directory = Path(run_dir) / LEDGER_DIR
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / file_name
        self.events = events
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)

    @classmethod
    def for_actor(cls, run_dir: str | os.PathLike[str], actor_id: int, sender_id: str) -> LedgerWriter:
        return cls(run_dir, f"actor{actor_id}-{sender_id}.csv", ACTOR_EVENTS)

    @classmethod
    def for_learner(cls, run_dir: str | os.PathLike[str], learner_id: str) -> LedgerWriter:
        return cls(run_dir, f"learner-{learner_id}.csv", LEARNER_EVENTS)

    def write(self, event: str, chunks: Iterable[Any], version: int | None = None) -> None:
        """One line per chunk (anything with ``actor_id``, ``sender_id`` and ``sequence``)."""
        if event not in self.events:
            raise ValueError(f"{event!r} is not a ledger event of this file (one of {', '.join(self.events)})")
        now, tail = f"{time.time():.3f}", "" if version is None else f",{int(version)}"
        self._append("".join(f"{now},{event},{c.actor_id},{c.sender_id},{c.sequence}{tail}\n" for c in chunks
                             if c.sender_id))  # a chunk without an identity (a hand-made one) has no fate to keep

    def started(self, version: int) -> None:
        """A learner's first line: the policy version it resumed at (0: from scratch)."""
        self._append(f"{time.time():.3f},started,{NO_CHUNK},,0,{int(version)}\n")

    def _append(self, text: str) -> None:
        if text and self._fd >= 0:
            os.write(self._fd, text.encode())

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def ledger_files(run_dir: str | os.PathLike[str]) -> dict[str, list[Path]]:
    """The run's ledger files by the kind of process that wrote them ('actor', 'learner')."""
    directory = Path(run_dir) / LEDGER_DIR
    files = sorted(directory.glob("*.csv")) if directory.is_dir() else []
    return {"actor": [f for f in files if f.name.startswith("actor")],
            "learner": [f for f in files if f.name.startswith("learner-")]}


def read_entries(path: Path) -> Iterator[Entry]:
    """A ledger file's lines; a last line cut short (the writer killed mid-write) is skipped."""
    with open(path, newline="") as f:
        for row in csv.reader(f):
            if len(row) not in (5, 6):
                continue
            try:
                version = int(row[5]) if len(row) == 6 else None
                yield Entry(float(row[0]), row[1], int(row[2]), row[3], int(row[4]), version)
            except ValueError:
                continue
