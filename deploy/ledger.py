"""Reconcile a run's chunk ledger (``protocol/ledger.py``): where every chunk went.

Two equations, per actor and in total, each term a count of chunk identities or of arrivals:

* the actors' side: **sent = acknowledged + in flight at stop + given up**; in flight at
  stop is what an actor process still held when it ended (stopped, or killed with it);
* the learners' side: **received = used + dropped stale + duplicates + unsettled at a
  learner's end**, over every arrival at every learner process; unsettled arrivals are
  those waiting in a batch when their learner ended (a killed learner's are resent to its
  successor and arrive again there).

Beside the equations, the identities are checked against each other, which counts alone
cannot do: no chunk trained on twice, none both trained on and dropped, none settled that
no actor sent, none acknowledged to an actor that no learner settled, and none *lost*: taken
in by a learner, never settled by any, and neither still held by its actor at the end nor
given up by it.

"Trained on" means in the weights the run kept. A learner killed after an update and before
its next checkpoint loses that update: its successor resumes at the checkpoint's version
(its ``started`` line), so the killed learner's uses above that version are *rolled back*.
A rolled-back chunk its actor had not yet heard about is resent and trained on again, which
is right, not twice; one whose acknowledgement had reached the actor is gone from the
weights for good (the result's ``rolled_back["not_retrained"]``: the price of acknowledging
after the update rather than after the checkpoint, at most ``learner.checkpoint_interval_s``
of chunks per learner death).
"""

from __future__ import annotations

import collections
import os
from collections.abc import Iterable
from typing import Any

from protocol.ledger import Entry, ledger_files, read_entries

Identity = tuple[int, str, int]
ACTOR_TERMS = ("sent", "acknowledged", "in_flight_at_stop", "given_up")
LEARNER_TERMS = ("received", "used", "dropped_stale", "duplicates", "unsettled_at_learner_end")
CHECKS = ("used_twice", "used_and_stale", "settled_never_sent", "acknowledged_never_settled", "lost")


def reconcile(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """Per actor and total counts, the two equations' balance, and every check's count (0 is right)."""
    files = ledger_files(run_dir)
    actor_incarnations = [list(read_entries(path)) for path in files["actor"]]
    # In the order they ran: each one's first line is its start.
    learner_incarnations = sorted((list(read_entries(path)) for path in files["learner"]),
                                  key=lambda entries: entries[0].time if entries else float("inf"))
    kept_through = _kept_through(learner_incarnations)
    if not actor_incarnations and not learner_incarnations:
        raise FileNotFoundError(f"{os.fspath(run_dir)} holds no chunk ledger (ledger/*.csv): it is written by "
                                "runs since the ledger came in; point at such a run's directory")

    per_actor: dict[int, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    sent: set[Identity] = set()
    acknowledged: set[Identity] = set()
    given_up: set[Identity] = set()
    held_at_end: set[Identity] = set()
    for entries in actor_incarnations:
        by_event = _identities(entries)
        ended_holding = by_event["sent"] - by_event["done"] - by_event["given_up"]
        sent |= by_event["sent"]
        acknowledged |= by_event["done"]
        given_up |= by_event["given_up"]
        held_at_end |= ended_holding
        for term, ids in (("sent", by_event["sent"]), ("acknowledged", by_event["done"]),
                          ("given_up", by_event["given_up"]), ("in_flight_at_stop", ended_holding)):
            for actor, _, _ in ids:
                per_actor[actor][term] += 1

    used: collections.Counter[Identity] = collections.Counter()  # uses in the weights kept
    rolled_back: set[Identity] = set()
    stale: set[Identity] = set()
    received: set[Identity] = set()
    for entries, kept_version in zip(learner_incarnations, kept_through):
        arrivals: set[Identity] = set()
        settled: set[Identity] = set()
        for entry in entries:
            if entry.event == "started":
                continue  # a line about the process, not a chunk
            counts = per_actor[entry.actor]
            if entry.event in ("received", "duplicate"):
                counts["received"] += 1
                counts["duplicates"] += entry.event == "duplicate"
                if entry.event == "received":
                    arrivals.add(entry.identity)
                    received.add(entry.identity)
            elif entry.event == "used":
                counts["used"] += 1
                settled.add(entry.identity)
                if entry.version is not None and entry.version > kept_version:
                    rolled_back.add(entry.identity)
                else:
                    used[entry.identity] += 1
            elif entry.event == "stale":
                counts["dropped_stale"] += 1
                stale.add(entry.identity)
                settled.add(entry.identity)
        for actor, _, _ in arrivals - settled:
            per_actor[actor]["unsettled_at_learner_end"] += 1

    settled_anywhere = set(used) | rolled_back | stale
    checks = {
        "used_twice": sum(1 for n in used.values() if n > 1),
        "used_and_stale": len(set(used) & stale),
        "settled_never_sent": len(settled_anywhere - sent) if actor_incarnations else 0,
        "acknowledged_never_settled": len(acknowledged - settled_anywhere),
        "lost": len(received - settled_anywhere - held_at_end - given_up),
    }
    rolled = {"uses": len(rolled_back), "not_retrained": len(rolled_back - set(used))}
    actors = {actor: _balanced(counts) for actor, counts in sorted(per_actor.items())}
    total = _balanced(sum((collections.Counter(c) for c in per_actor.values()), collections.Counter()))
    return {"actors": actors, "total": total, "checks": checks, "taken_in": len(received), "rolled_back": rolled,
            "processes": {"actor": len(actor_incarnations), "learner": len(learner_incarnations)},
            "holds": all(a["actor_side_holds"] and a["learner_side_holds"] for a in [*actors.values(), total])
            and not any(checks.values())}


def _kept_through(learner_incarnations: list[list[Entry]]) -> list[float]:
    """Per learner process, the highest version of its updates that later ones resumed from
    (every later one's ``started`` version, the lowest of them; no limit for the last)."""
    limits: list[float] = []
    limit = float("inf")
    for entries in reversed(learner_incarnations):
        limits.append(limit)
        if entries and entries[0].event == "started" and entries[0].version is not None:
            limit = min(limit, entries[0].version)
    return limits[::-1]


def _identities(entries: Iterable[Entry]) -> dict[str, set[Identity]]:
    by_event: dict[str, set[Identity]] = collections.defaultdict(set)
    for entry in entries:
        by_event[entry.event].add(entry.identity)
    return by_event


def _balanced(counts: collections.Counter[str]) -> dict[str, Any]:
    row: dict[str, Any] = {term: int(counts[term]) for term in (*ACTOR_TERMS, *LEARNER_TERMS)}
    row["actor_side_holds"] = row["sent"] == row["acknowledged"] + row["in_flight_at_stop"] + row["given_up"] \
        and all(row[t] >= 0 for t in ACTOR_TERMS)
    row["learner_side_holds"] = row["received"] == sum(row[t] for t in LEARNER_TERMS[1:]) \
        and all(row[t] >= 0 for t in LEARNER_TERMS)
    return row


def describe(result: dict[str, Any]) -> str:
    """The ledger as a few lines of text (gcrl inspect --ledger)."""
    lines = [f"chunk ledger of {result['processes']['actor']} actor and {result['processes']['learner']} "
             f"learner processes: {'it reconciles' if result['holds'] else 'IT DOES NOT RECONCILE'}"]
    for name, row in [*((f"actor{a}", r) for a, r in result["actors"].items()), ("total", result["total"])]:
        lines.append(f"  {name:<7} sent {row['sent']} = acknowledged {row['acknowledged']} + in flight at stop "
                     f"{row['in_flight_at_stop']} + given up {row['given_up']}"
                     f"{'' if row['actor_side_holds'] else '  (DOES NOT ADD UP)'}")
        lines.append(f"  {'':<7} received {row['received']} = used {row['used']} + dropped stale "
                     f"{row['dropped_stale']} + duplicates {row['duplicates']} + unsettled at a learner's end "
                     f"{row['unsettled_at_learner_end']}{'' if row['learner_side_holds'] else '  (DOES NOT ADD UP)'}")
    rolled = result["rolled_back"]
    if rolled["uses"]:
        lines.append(f"  rolled back: {rolled['uses']} chunks' updates died with a learner before its checkpoint; "
                     f"{rolled['uses'] - rolled['not_retrained']} resent and trained on again, "
                     f"{rolled['not_retrained']} acknowledged already and so not")
    lines.append("  checks: " + ", ".join(f"{name.replace('_', ' ')} {n}" for name, n in result["checks"].items()))
    return "\n".join(lines)
