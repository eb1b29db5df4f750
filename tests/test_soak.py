"""benchmarks/soak.py's judgement on synthetic samples: growth is each process's own after its
warm-up (a restart is not growth), a throughput dip is flagged, and every goal says pass or FAIL."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.append(str(Path(__file__).resolve().parents[1] / "benchmarks"))  # after the packages: benchmarks/detector_service.py must not shadow them
from soak import (  # noqa: E402
    block,
    combine_bursts,
    episodes_lost,
    growth_by_process,
    growth_by_role,
    judge,
    markdown,
    overall,
    steadiness,
    summary_text,
    windows,
)

WARMUP_S = 120.0


def life(name, pid, born_s, rss_by_age, fds=20):
    """Samples of one process every 60 s of its life: rss_by_age(age_s) -> MB."""
    return [{"t_s": born_s + age, "name": name, "pid": pid, "age_s": age, "rss_mb": rss_by_age(age), "fds": fds}
            for age in range(0, 601, 60)]


def test_growth_counts_from_warm_up_only():
    # 100 MB at birth, 180 MB at warm-up (imports, buffers), then 0.01 MB/s: 4.8 MB by 600 s.
    samples = life("learner", 11, 0, lambda age: 100 + min(age, 120) * 80 / 120 + max(0, age - 120) * 0.01)
    (proc,) = growth_by_process(samples, WARMUP_S)
    assert proc["rss_growth_mb"] == 4.8 and proc["measured_s"] == 480
    assert proc["fd_growth"] == 0


def test_a_restarted_process_is_not_growth():
    first = life("actor0", 11, 0, lambda age: 200)
    second = life("actor0", 12, 660, lambda age: 260)  # the restart starts 60 MB higher, then stays flat
    roles = growth_by_role(first + second, WARMUP_S)
    actor0 = roles["actor0"]
    assert actor0["processes"] == 2 and actor0["processes_past_warmup"] == 2
    assert actor0["pid"] == 12 and actor0["rss_mb"] == 260
    assert actor0["max_rss_growth_mb"] == 0 and actor0["rss_growth_mb"] == 0


def test_the_largest_growth_of_any_process_is_the_roles():
    leaky = life("detector", 21, 0, lambda age: 150 + age * 0.1)  # +48 MB from 120 s to 600 s
    fresh = life("detector", 22, 660, lambda age: 150)[:1]  # just restarted: still warming
    roles = growth_by_role(leaky + fresh, WARMUP_S)
    detector = roles["detector"]
    assert detector["pid"] == 22 and detector["rss_growth_mb"] is None
    assert detector["max_rss_growth_mb"] == 48.0 and detector["max_rss_growth_pid"] == 21
    assert detector["max_rss_growth_over_s"] == 480


def snapshots(rates, span_s=300.0, last_span_s=None):
    """Totals at each report from each window's env steps/s."""
    snaps, total, t = [{"t_s": 0.0, "env_steps": 0.0, "samples_trained": 0.0, "updates": 0.0}], 0.0, 0.0
    for i, rate in enumerate(rates):
        span = last_span_s if last_span_s and i == len(rates) - 1 else span_s
        t, total = t + span, total + rate * span
        snaps.append({"t_s": t, "env_steps": total, "samples_trained": total, "updates": total / 128})
    return snaps


def test_a_throughput_dip_is_flagged_and_a_short_last_window_not_judged():
    faults = [{"name": "kill_learner", "t_s": 650.0}]
    wins = windows(snapshots([90, 88, 60, 92, 91, 10], last_span_s=40), faults)
    assert [w["faults"] for w in wins][2] == ["kill_learner"]
    steady = steadiness(wins, min_span_s=150)
    assert steady["windows_judged"] == 5 and steady["median_env_steps_per_s"] == 90
    assert steady["unsteady_windows"] == [2]  # 60 is a third under the median
    assert not wins[-1]["judged"]  # 40 s: too short to judge, shown anyway
    assert all(wins[i]["steady"] for i in (0, 1, 3, 4))


def passing_totals(**changes):
    totals = {"faults_injected": 40, "faults_survived": 40, "chunks_lost": 0.0, "chunks_accepted": 6000.0,
              "episodes_lost": 0, "episodes_finished": 8000}
    return {**totals, **changes}


def test_goals_pass_fail_and_not_judged():
    samples = life("launcher", 1, 0, lambda age: 90) + life("learner", 2, 0, lambda age: 300 + age * 0.2)
    roles = growth_by_role(samples, WARMUP_S)
    steady = steadiness(windows(snapshots([90, 91, 89]), []), 150)
    goals = judge(roles, steady, passing_totals(), WARMUP_S)
    verdicts = {g["goal"]: g["verdict"] for g in goals}
    assert verdicts["launcher: RSS growth after warm-up < 50 MB"] == "pass"
    assert verdicts["learner: RSS growth after warm-up < 50 MB"] == "FAIL"  # +96 MB
    assert overall(goals) == "FAIL"

    flat = growth_by_role(life("launcher", 1, 0, lambda age: 90), WARMUP_S)
    assert overall(judge(flat, steady, passing_totals(), WARMUP_S)) == "PASS"
    assert overall(judge(flat, steady, passing_totals(chunks_lost=1.0), WARMUP_S)) == "FAIL"
    assert overall(judge(flat, steady, passing_totals(faults_survived=39), WARMUP_S)) == "FAIL"
    young = growth_by_role(life("actor0", 3, 0, lambda age: 90)[:2], WARMUP_S)  # died at 60 s of age
    assert overall(judge(young, steady, passing_totals(), WARMUP_S)) == "INCOMPLETE"


def test_episodes_lost_are_matched_by_identity():
    # (actor, env, episode, seed): actor0's episode 2 is lost; actor1's episode 1 was archived but its
    # announcement missed: a count per actor (2 vs 2) would have hidden the loss.
    finished = {(0, 0, 1, 5), (0, 0, 2, 5), (1, 0, 2, 6)}
    archived = {(0, 0, 1, 5), (1, 0, 1, 6), (1, 0, 2, 6)}
    lost = episodes_lost(finished, archived)
    assert lost == {"episodes_lost": 1, "episodes_lost_first": [[0, 0, 2, 5]], "episodes_archived_unannounced": 1}


def test_bursts_combine_counts_added_checks_all_held():
    combined = combine_bursts([{"sent_total": 5, "all_malformed_counted": True},
                               {"sent_total": 7, "all_malformed_counted": False, "expected_x": 2}])
    assert combined == {"sent_total": 12, "all_malformed_counted": False, "expected_x": 2}


def test_reports_render():
    samples = life("launcher", 1, 0, lambda age: 90) + life("actor0", 2, 0, lambda age: 120)
    roles = growth_by_role(samples, WARMUP_S)
    wins = windows(snapshots([90, 91]), [])
    steady = steadiness(wins, 150)
    totals = {**passing_totals(), "chunks_used": 5990.0, "episodes_archived": 8000}
    faults = [{"n": 1, "name": "kill_actor", "t_s": 90.0, "survived": True, "noticed_s": 1.2, "judged_t_s": 99.0}]
    text = block(600, roles, wins[-1], totals, faults)
    assert "launcher" in text and "survived 1" in text
    goals = judge(roles, steady, totals, WARMUP_S)
    summary = {**totals, "minutes_run": 10.0, "warmup_s": WARMUP_S, "verdict": overall(goals)}
    result = {"summary": summary, "goals": goals, "windows": wins, "roles": roles, "steadiness": steady,
              "faults": faults, "settings": {"minutes": 10}}
    assert "verdict: PASS" in summary_text(result)
    assert "| launcher |" in markdown(result)
