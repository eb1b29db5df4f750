"""The interleaved collect-only benchmark's bare loops count only while they run.

``benchmarks/system/collect_interleaved.py`` freezes the system and the bare loops in turns;
its ratios are right only if a frozen loop's counters stand still and a resumed one's go on.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from benchmarks.system.collect_interleaved import CPU_S, STEPS, BareLoops
from testkit.poll import wait_until

pytestmark = pytest.mark.timeout(300)


def stopped(pid: int) -> bool:
    """Has the kernel stopped ``pid`` (state T in /proc)?"""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2] == "T"


def test_a_frozen_bare_loop_counts_nothing_and_a_resumed_one_goes_on():
    loops = BareLoops(1, ["env.image_size=48", "env.n_objects=1", "actors.envs_per_actor=2"])
    pid = loops.procs[0].pid
    try:
        loops.freeze()
        wait_until(lambda: stopped(pid), 30, "the bare loop to stop", 0.05)
        frozen = loops.totals()
        time.sleep(0.3)  # however long: a stopped process takes no step
        assert loops.totals() == frozen
        loops.run()
        wait_until(lambda: loops.totals()[STEPS] >= frozen[STEPS] + 20, 120, "the resumed loop's steps", 0.05)
        now = loops.totals()
        assert (now[STEPS] - frozen[STEPS]) % 2 == 0, "steps count in whole batches of the loop's envs"
        assert now[CPU_S] > frozen[CPU_S]
    finally:
        loops.close()
    assert all(not p.is_alive() for p in loops.procs)
