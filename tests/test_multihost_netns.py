"""The system across four network namespaces (testkit.netns): router | learner + detector |
actor | actor, the processes a multi-host user starts. The test cuts one actor's link for
10 s, restores it, and checks that the actor's chunks reach the learner again, that the other
actor never stopped, and that every process is alive and stops cleanly on SIGTERM.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from deploy.ledger import describe, reconcile
from testkit.netns import System, can_make_namespaces
from testkit.poll import wait_until

CUT_S = 10.0  # three of the namespaced system's Zenoh leases (testkit.netns: zenoh.lease_s=3): the cut host is declared gone

pytestmark = [
    pytest.mark.skipif(not can_make_namespaces(),
                       reason="needs root and iproute2 to make network namespaces (ip netns)"),
    # Four namespaced systems' processes and a cut of 10 s or more: tests/check.sh runs it with
    # nothing beside it. (Beside launched systems it once failed 2 runs in 4, both actors paused
    # on acks the router had dropped; the learner now repeats its acks. deploy/README.md.)
    pytest.mark.alone,
]


def test_two_actor_hosts_survive_a_cut_link(tmp_path: Path) -> None:
    with System(tmp_path / "run", tmp_path / "logs") as system:
        probe, received, dump = system.probe, system.probe.received, system.dump
        try:
            wait_until(lambda: received(0) >= 3 and received(1) >= 3 and probe.figure("learner", "version") >= 3,
                       90, "both actors' chunks to reach the learner and two updates")
        except AssertionError:
            pytest.fail(f"training did not start across namespaces:\n{dump()}")

        # Cut actor1's host off for at least CUT_S: actor0 must keep going meanwhile. The cut
        # lasts until actor0 has sent 3 more chunks as well, so a loaded machine, where actor0
        # may sit at its in-flight bound for a while, makes the cut longer, not the test fail.
        before_cut = {i: received(i) for i in (0, 1)}
        system.hosts.set_link("cpu1", up=False)
        cut_at = time.monotonic()
        timeline = []  # (s since the cut, actor0's chunks, actor1's chunks, learner version)

        def cut_long_enough() -> bool:
            timeline.append((round(time.monotonic() - cut_at, 1), received(0), received(1),
                             probe.figure("learner", "version")))
            return time.monotonic() - cut_at >= CUT_S and received(0) >= before_cut[0] + 3

        try:
            wait_until(cut_long_enough, CUT_S + 60, "actor0's chunks to go on while actor1's link is down")
        except AssertionError:
            pytest.fail(f"actor0 stopped while actor1's link was down: {timeline[-5:]}\n{dump()}")
        during = {i: received(i) for i in (0, 1)}
        system.hosts.set_link("cpu1", up=True)
        print("during the cut (s, actor0 chunks, actor1 chunks, version), last samples:", timeline[-5:])
        restored_from = during[1]
        try:
            wait_until(lambda: received(1) >= restored_from + 3, 40, "actor1's chunks to flow again after restore")
        except AssertionError:
            pytest.fail(f"actor1 did not come back (received {received(1)}, was {restored_from}):\n{dump()}")
        # actor0 goes on too; on a loaded machine it may be paused at its in-flight bound while the
        # learner trains on actor1's resent chunks, so wait for it rather than look once.
        try:
            wait_until(lambda: received(0) > during[0], 40, "actor0's chunks to go on after the restore")
        except AssertionError:
            pytest.fail(f"actor0 stopped after the restore (received {received(0)}, was {during[0]}):\n{dump()}")
        # What actor1 sent into the cut link is held until the learner has trained on it and
        # resent after the restore: none is given up (the one way a chunk could be lost).
        assert "chunks_held" in probe.latest["actor1"]["figures"], "actor1 publishes no chunk-holding figures"
        assert probe.figure("actor1", "chunks_written_off") == 0, dump()
        assert "now acting with policy version" in (system.logs / "actor1.log").read_text()

        for name, proc in system.procs.items():
            assert proc.poll() is None, f"{name} died:\n{dump()}"
        # Responsive: fresh stats from learner and both actors after the restore.
        version = probe.figure("learner", "version")
        wait_until(lambda: probe.figure("learner", "version") > version, 30, "another learner update")
        for name in ("actor0", "actor1", "detector"):
            assert probe.seen(name), f"no stats from {name}"

        # Clean stop: SIGTERM each role, actors first; each exits on its own with 0.
        codes = system.stop()
        assert all(code == 0 for code in codes.values()), f"exit statuses {codes} (hung: deadlocked?):\n{dump()}"
    assert (tmp_path / "run" / "checkpoints").exists()
    # What actor1 sent into the cut link and resent after it: each chunk counted once.
    ledger = reconcile(tmp_path / "run")
    assert ledger["processes"] == {"actor": 2, "learner": 1} and ledger["holds"], describe(ledger)
