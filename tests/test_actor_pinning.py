"""actors.pin_cpu: each actor keeps to one CPU of those it may use, in turn by its id."""

from __future__ import annotations

import os
import threading

import pytest

from actors.process import pin_to_cpu

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="this OS cannot pin threads")


def affinity_after_pinning(actor_id: int) -> set[int]:
    # In a thread of its own: pinning takes the calling thread (and those it starts), not the test's.
    seen: list[set[int]] = []
    thread = threading.Thread(target=lambda: (pin_to_cpu(actor_id), seen.append(os.sched_getaffinity(0))))
    thread.start()
    thread.join()
    return seen[0]


def test_actors_take_the_allowed_cpus_in_turn_and_leave_the_caller_as_it_was():
    allowed = sorted(os.sched_getaffinity(0))
    for actor_id in range(2 * len(allowed) + 1):
        assert affinity_after_pinning(actor_id) == {allowed[actor_id % len(allowed)]}, actor_id
    assert sorted(os.sched_getaffinity(0)) == allowed
