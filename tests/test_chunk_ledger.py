"""The chunk ledger: each process's file survives its SIGKILL, and the run's counts reconcile.

The launched case (a learner killed mid-run, whose batch is resent to its successor) is in
tests/test_faults.py::test_learner_death_pauses_actors_and_restart_resumes; here the rules
of the reconciliation itself, on ledgers written through the same writer the roles use.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from deploy.ledger import describe, reconcile
from protocol.ledger import LedgerWriter, ledger_files, read_entries


@dataclass
class C:
    actor_id: int
    sender_id: str
    sequence: int


def chunks(actor: int, sender: str, sequences: range | list[int]) -> list[C]:
    return [C(actor, sender, s) for s in sequences]


def test_a_run_with_a_killed_learner_reconciles(tmp_path: Path) -> None:
    a0 = LedgerWriter.for_actor(tmp_path, 0, "p0")
    first, second = LedgerWriter.for_learner(tmp_path, "L1"), LedgerWriter.for_learner(tmp_path, "L2")
    a0.write("sent", chunks(0, "p0", range(10)))
    first.write("received", chunks(0, "p0", range(6)))
    first.write("used", chunks(0, "p0", range(4)))
    a0.write("done", chunks(0, "p0", range(4)))
    # the first learner dies with 4 and 5 in its batch; the actor resends 4..9 to the second,
    # whose checkpoint said done through 3
    second.write("received", chunks(0, "p0", range(4, 10)))
    second.write("stale", chunks(0, "p0", [4]))
    second.write("used", chunks(0, "p0", range(5, 9)))
    a0.write("done", chunks(0, "p0", range(4, 9)))
    result = reconcile(tmp_path)
    assert result["holds"], describe(result)
    row = result["actors"][0]
    assert (row["sent"], row["acknowledged"], row["in_flight_at_stop"], row["given_up"]) == (10, 9, 1, 0)
    assert (row["received"], row["used"], row["dropped_stale"], row["duplicates"],
            row["unsettled_at_learner_end"]) == (12, 8, 1, 0, 3)
    assert result["checks"]["lost"] == 0


def test_a_chunk_trained_twice_or_lost_is_named(tmp_path: Path) -> None:
    actor, learner = LedgerWriter.for_actor(tmp_path, 1, "p1"), LedgerWriter.for_learner(tmp_path, "L")
    actor.write("sent", chunks(1, "p1", range(3)))
    learner.write("received", chunks(1, "p1", range(3)))
    learner.write("used", chunks(1, "p1", [0, 0]))  # trained on twice
    actor.write("done", chunks(1, "p1", range(3)))  # 1 and 2 acknowledged, yet no learner settled them
    result = reconcile(tmp_path)
    assert not result["holds"]
    assert result["checks"]["used_twice"] == 1
    assert result["checks"]["acknowledged_never_settled"] == 2
    assert "IT DOES NOT RECONCILE" in describe(result)


def test_a_use_rolled_back_with_its_learner_and_trained_again_is_not_trained_twice(tmp_path: Path) -> None:
    a0 = LedgerWriter.for_actor(tmp_path, 0, "p0")
    first, second = LedgerWriter.for_learner(tmp_path, "L1"), LedgerWriter.for_learner(tmp_path, "L2")
    first.started(0)
    a0.write("sent", chunks(0, "p0", range(6)))
    first.write("received", chunks(0, "p0", range(6)))
    first.write("used", chunks(0, "p0", [0, 1]), version=1)  # checkpointed at version 1
    a0.write("done", chunks(0, "p0", [0, 1]))
    first.write("used", chunks(0, "p0", [2, 3]), version=2)
    a0.write("done", chunks(0, "p0", [2]))  # only 2's acknowledgement arrives before the SIGKILL
    first.write("used", chunks(0, "p0", [4]), version=3)  # killed before 4's acknowledgement
    # The successor resumes at version 1: the updates that made 2 and 3 are gone with the first.
    second.started(1)
    second.write("received", chunks(0, "p0", [3, 4, 5]))  # resent: never acknowledged
    second.write("used", chunks(0, "p0", [3, 4, 5]), version=2)
    a0.write("done", chunks(0, "p0", [3, 4, 5]))
    result = reconcile(tmp_path)
    assert result["holds"], describe(result)
    assert result["rolled_back"] == {"uses": 3, "not_retrained": 1}  # 2 was acknowledged: gone for good
    assert list(result["actors"]) == [0] and result["actors"][0]["used"] == 8
    assert "3 chunks' updates died with a learner" in describe(result)
    # Trained on twice within the weights kept is still named.
    second.write("used", chunks(0, "p0", [5]), version=3)
    assert reconcile(tmp_path)["checks"]["used_twice"] == 1


def test_a_learner_that_kept_its_updates_rolls_nothing_back(tmp_path: Path) -> None:
    first, second = LedgerWriter.for_learner(tmp_path, "L1"), LedgerWriter.for_learner(tmp_path, "L2")
    first.started(0)
    first.write("received", chunks(0, "p", range(2)))
    first.write("used", chunks(0, "p", range(2)), version=4)
    second.started(4)  # resumed at the checkpoint of that very update
    second.write("received", chunks(0, "p", [0]))
    second.write("used", chunks(0, "p", [0]), version=5)  # so this is a second use
    result = reconcile(tmp_path)
    assert result["rolled_back"]["uses"] == 0 and result["checks"]["used_twice"] == 1


def test_given_up_and_in_flight_are_not_lost(tmp_path: Path) -> None:
    actor, learner = LedgerWriter.for_actor(tmp_path, 0, "p"), LedgerWriter.for_learner(tmp_path, "L")
    actor.write("sent", chunks(0, "p", range(4)))
    learner.write("received", chunks(0, "p", range(4)))  # the learner ends with all four waiting
    actor.write("given_up", chunks(0, "p", [0]))
    result = reconcile(tmp_path)
    assert result["holds"], describe(result)
    assert result["actors"][0]["in_flight_at_stop"] == 3 and result["checks"]["lost"] == 0


def _write_then_wait(run_dir: str, written: Any) -> None:
    writer = LedgerWriter.for_learner(run_dir, "killed")
    writer.write("received", chunks(0, "p", range(5)))
    written.set()
    while True:  # until the test's SIGKILL
        time.sleep(1)


def test_lines_written_before_a_sigkill_are_kept(tmp_path: Path) -> None:
    context = multiprocessing.get_context("spawn")
    written = context.Event()
    process = context.Process(target=_write_then_wait, args=(str(tmp_path), written))
    process.start()
    try:
        assert written.wait(120), "the writer process did not start"
    finally:
        process.kill()
        process.join()
    (path,) = ledger_files(tmp_path)["learner"]
    assert [e.sequence for e in read_entries(path)] == [0, 1, 2, 3, 4]


def test_no_ledger_says_what_to_point_at(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no chunk ledger"):
        reconcile(tmp_path)
