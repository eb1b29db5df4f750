"""What tests and benchmarks need to drive the real system, written once.

- :mod:`testkit.poll`: wait for a condition with a generous bound (never race a clock);
- :mod:`testkit.launching`: ``gcrl launch`` as a subprocess, its ``processes.json``, its logs,
  whether a pid still runs;
- :mod:`testkit.chunks`: hand-built ``TrajectoryChunk`` and ``EpisodeSummary`` messages;
- :mod:`testkit.loopback`: a private Zenoh network on loopback (one run id, one listener,
  no gossip) and the threaded detector service on it.

Watching a run's Stats is ``protocol.stats_watch.StatsWatch`` (the live view uses it too).
``tests/conftest.py`` exposes these as fixtures. The package is importable because tests and
benchmarks run from the repository root; production code never imports it.
"""
