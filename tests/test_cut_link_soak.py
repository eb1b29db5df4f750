"""The cut-link soak's verdict and report (benchmarks/reliability/cut_link_soak.py), from records.

The committed run's report is rebuilt from its JSON in tests/test_committed_reports.py.
"""

from __future__ import annotations

import copy

from benchmarks.reliability.cut_link_soak import judge, markdown, memory_growth


def record() -> dict:
    samples = [{"t": t, "received": [10.0 * t, 9.0 * t], "version": t, "routers": [1.0, 1.0],
                "rss_mb": {"router": 50.0, "learner": 400.0 + t / 100, "detector": 70.0, "actor0": 300.0,
                           "actor1": 300.0}} for t in (0.0, 130.0, 600.0)]
    figures = {"settings": {"minutes": 10, "cut_every_s": 120, "cut_s": 10, "heal_within_s": 105},
               "minutes_run": 10.0, "exit_codes": {"actor0": 0, "actor1": 0, "learner": 0, "detector": 0, "router": 0},
               "cuts": [{"at_s": 60.0, "actor": 1, "cut_s": 10, "other_sent_during_cut": 12.0,
                         "recovered_after_s": 2.5, "version": 40.0},
                        {"at_s": 180.0, "actor": 0, "cut_s": 10, "other_sent_during_cut": 9.0,
                         "recovered_after_s": 3.0, "version": 90.0}],
               "samples": samples, "memory_growth_mb": memory_growth(samples, 120.0),
               "ledger": {"holds": True, "checks": {"lost": 0}, "text": "chunk ledger ...: it reconciles"}}
    return {"benchmark": "cut_link_soak", "figures": figures,
            "provenance": {"command": "python -m benchmarks.reliability.cut_link_soak", "date": "2026-12-24",
                           "commit": "0123456789abcdef", "load_average": [1.0, 1.0, 1.0],
                           "machine": {"cpu_model": "AMD EPYC", "cpu": "x86_64", "cpu_count": 2}}}


def verdicts(figures: dict) -> dict[str, str]:
    return {g["goal"].split(":")[0]: g["verdict"] for g in judge(figures)}


def test_a_run_where_everything_healed_passes_and_its_report_names_each_cut():
    rec = record()
    assert rec["figures"]["memory_growth_mb"]["learner"] == 4.7
    assert set(verdicts(rec["figures"]).values()) == {"PASS"}
    rec["figures"]["goals"], rec["figures"]["verdict"] = judge(rec["figures"]), "PASS"
    md = markdown(rec)
    assert "| 2 | 180 | actor0 | 9 | 3.0 | 90 |" in md and "**Verdict: PASS**" in md
    assert "| learner | 401.3 | 406.0 | +4.7 |" in md


def test_a_cut_that_never_healed_a_lost_chunk_or_a_hung_role_fails_its_goal():
    for broken, goal in [
        (lambda f: f["cuts"][1].update(recovered_after_s=None), "every cut healed"),
        (lambda f: f["cuts"][0].update(other_sent_during_cut=0.0), "the other actor kept sending during every cut"),
        (lambda f: f["ledger"].update(holds=False), "the chunk ledger reconciles, none lost"),
        (lambda f: f["ledger"]["checks"].update(lost=2), "the chunk ledger reconciles, none lost"),
        (lambda f: f["exit_codes"].update(actor1="hung"), "every role stopped on SIGTERM with exit status 0"),
        (lambda f: f["memory_growth_mb"].update(actor0=80.0), "memory flat"),
    ]:
        figures = copy.deepcopy(record()["figures"])
        broken(figures)
        failed = [name for name, verdict in verdicts(figures).items() if verdict == "FAIL"]
        assert failed == [goal], (goal, failed)
