"""benchmarks/reliability/soak.py's judgement on synthetic samples: growth is each process's own after its
warm-up (a restart is not growth), a throughput dip is flagged, and every goal says pass or FAIL;
a dip is told apart as the machine crowded by other jobs or the run slowed by itself."""

from __future__ import annotations

import os
from pathlib import Path

from benchmarks.record import provenance
from benchmarks.reliability.soak import cpu_seconds, run_cpu_s
from benchmarks.reliability.soak_report import (
    block,
    combine_bursts,
    cpu_steadiness,
    episodes_lost,
    growth_by_process,
    growth_by_role,
    judge,
    markdown,
    overall,
    role_cpu_per_step,
    steadiness,
    summary_text,
    unsteady_notes,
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
    assert "| launcher |" in markdown(result, provenance())


def proc(name, pid, cpu_s, children_cpu_s=0.0):
    return {"t_s": 0.0, "name": name, "pid": pid, "age_s": 0.0, "rss_mb": 1.0, "fds": 1, "cpu_s": cpu_s,
            "children_cpu_s": children_cpu_s}


def test_the_runs_cpu_counts_a_role_killed_and_restarted_between_two_ticks_whole():
    before = [proc("launcher", 1, 5.0), proc("actor0", 11, 100.0), proc("actor1", 12, 100.0)]
    # actor0 used 30 s more, was killed and reaped (its 130 s are now the launcher's children's),
    # and its successor has used 3 s: the sum grows by what everybody used, the dead one's last 30 s too.
    after = [proc("launcher", 1, 5.5, children_cpu_s=130.0), proc("actor0", 13, 3.0), proc("actor1", 12, 130.0)]
    assert run_cpu_s(before) == 205.0 and run_cpu_s(after) == 268.5
    assert run_cpu_s(after[1:]) is None  # no launcher row: the sum would drop by its reaped children


def test_proc_stat_busy_and_all_cpu_seconds():
    text = "cpu  1000 50 300 8000 100 20 30 40 0 0\ncpu0 500 25 150 4000 50 10 15 20 0 0\n"
    tick = os.sysconf("SC_CLK_TCK")
    assert cpu_seconds(text) == {"machine_busy_cpu_s": 1400 / tick, "machine_all_cpu_s": 9540 / tick,
                                 "machine_steal_cpu_s": 40 / tick}


def cpu_snapshots(spec, span_s=300.0):
    """Totals at each report from each window's (env steps/s, own CPU s, machine busy CPU s, load at its end);
    the soak script itself uses 10 CPU s a window."""
    snaps = [{"t_s": 0.0, "env_steps": 0.0, "samples_trained": 0.0, "updates": 0.0, "run_cpu_s": 50.0,
              "machine_busy_cpu_s": 1000.0, "harness_cpu_s": 1.0, "load1": 1.5}]
    for rate, own, busy, load in spec:
        last = snaps[-1]
        snaps.append({"t_s": last["t_s"] + span_s, "env_steps": last["env_steps"] + rate * span_s,
                      "samples_trained": last["samples_trained"] + rate * span_s, "updates": 0.0,
                      "run_cpu_s": last["run_cpu_s"] + own, "machine_busy_cpu_s": last["machine_busy_cpu_s"] + busy,
                      "harness_cpu_s": last["harness_cpu_s"] + 10.0, "load1": load})
    return snaps


NORMAL = (300, 400.0, 450.0, 2.0)  # 225 env steps per own CPU-second; others 40 of 450 busy CPU s
CROWDED = (200, 267.0, 580.0, 7.5)  # as much per CPU-second, fewer CPU-seconds: others took 303 of 580
SLOWED = (200, 400.0, 440.0, 2.1)  # as many CPU-seconds, a third less done with each; others 30 of 440


def test_a_window_crowded_by_other_jobs_is_told_from_one_the_run_slowed_itself():
    wins = windows(cpu_snapshots([NORMAL, NORMAL, CROWDED, NORMAL, SLOWED, NORMAL]), [])
    crowded, slowed = wins[2], wins[4]
    assert (crowded["own_cpu_s"], crowded["machine_busy_cpu_s"], crowded["others_cpu_share"]) == (267.0, 580.0, 0.522)
    assert (crowded["load1_start"], crowded["load1_end"]) == (2.0, 7.5)
    assert wins[0]["env_steps_per_own_cpu_s"] == 225.0 and slowed["env_steps_per_own_cpu_s"] == 150.0
    assert slowed["others_cpu_share"] == 0.068

    steady = steadiness(wins, min_span_s=150)
    cpu = cpu_steadiness(wins, min_span_s=150)
    assert steady["unsteady_windows"] == [2, 4]  # both slow by the wall clock
    assert cpu["median_env_steps_per_own_cpu_s"] == 225.0
    assert cpu["unsteady_windows"] == [4]  # only the run that slowed itself does less per CPU-second
    assert crowded["cpu_steady"] and not slowed["cpu_steady"]

    notes = unsteady_notes(wins)
    assert len(notes) == 2
    assert notes[0].startswith("window 3 (600-900 s) slow: 0.67 of the median env steps/s")
    assert "other processes used 52% of the CPU (load 2.0 -> 7.5)" in notes[0]
    assert notes[1].startswith("window 5 (1200-1500 s) slow")
    assert "0.67 of the median env steps per own CPU-second" in notes[1]
    assert "other processes used only 7% of the CPU" in notes[1]

    goals = {g["goal"]: g for g in judge({}, steady, passing_totals(), WARMUP_S, cpu)}
    wall = goals["env steps/s within 20% of the median window (not in the verdict)"]
    assert wall["verdict"] == "FAIL" and wall["counts"] is False
    per_cpu = goals["env steps per own CPU-second within 20% of the median window"]
    assert per_cpu["verdict"] == "FAIL" and "ratios 0.67-1.00" in per_cpu["measured"]
    assert "counts" not in per_cpu  # the run that slowed itself fails the soak


def test_throughput_is_judged_per_own_cpu_second_and_the_wall_clock_is_shown_beside_it():
    flat = growth_by_role(life("launcher", 1, 0, lambda age: 90), WARMUP_S)
    # Steady by the wall clock, but window 2 spent half again as many CPU-seconds on it: the run slowed itself.
    wins = windows(cpu_snapshots([NORMAL, (300, 600.0, 620.0, 2.0), NORMAL]), [])
    steady, cpu = steadiness(wins, 150), cpu_steadiness(wins, 150)
    goals = judge(flat, steady, passing_totals(), WARMUP_S, cpu)
    assert [g["verdict"] for g in goals if g["goal"].startswith("env steps per own CPU-second")] == ["FAIL"]
    assert overall(goals) == "FAIL"
    assert unsteady_notes(wins) == ["window 2 (300-600 s) steady by wall clock, 0.67 of the median env steps per "
                                    "own CPU-second; other processes used only 2% of the CPU (load 2.0 -> 2.0)"]
    # Crowded by other jobs: slow by the wall clock, as much done per CPU-second: the soak passes.
    crowded = windows(cpu_snapshots([NORMAL, NORMAL, CROWDED, NORMAL]), [])
    goals = judge(flat, steadiness(crowded, 150), passing_totals(), WARMUP_S, cpu_steadiness(crowded, 150))
    assert [g["verdict"] for g in goals if g["goal"].startswith("env steps/s")] == ["FAIL"]
    assert overall(goals) == "PASS"
    # Without CPU figures (an older soak's snapshots) the CPU line is not judged and the wall clock decides.
    bare = windows(snapshots([90, 91, 60]), [])
    assert bare[0]["own_cpu_s"] is None and bare[0]["env_steps_per_own_cpu_s"] is None
    goals = judge(flat, steadiness(bare, 150), passing_totals(), WARMUP_S, cpu_steadiness(bare, 150))
    assert [g["verdict"] for g in goals if g["goal"].startswith("env steps per own CPU-second")] == ["not judged"]
    assert overall(goals) == "FAIL"


def test_each_window_says_what_its_episodes_were_like():
    base = {"t_s": 0.0, "env_steps": 0.0, "samples_trained": 0.0, "updates": 0.0, "episodes_finished": 0.0,
            "episode_steps": 0.0, "episodes_succeeded": 0.0, "episodes_touched": 0.0}
    later = {**base, "t_s": 300.0, "env_steps": 30000.0, "episodes_finished": 1000.0, "episode_steps": 30000.0,
             "episodes_succeeded": 250.0, "episodes_touched": 400.0}
    idle = {**later, "t_s": 600.0}
    first, second = windows([base, later, idle], [])
    assert (first["episodes"], first["mean_episode_length"], first["success_rate"], first["touch_rate"]) == \
        (1000, 30.0, 0.25, 0.4)
    assert second["episodes"] == 0 and second["mean_episode_length"] is None  # no episode ended: no mean
    old = windows(snapshots([90, 91]), [])  # an older soak's snapshots lack the figures
    assert old[0]["episodes"] is None and old[0]["success_rate"] is None


def probe_ticks(per_window_ms, span_s=300.0):
    """The sampler's ticks, every 10 s, each with the machine probe of its window."""
    return [{"t_s": i * span_s + t, "probe_ms": ms} for i, ms in enumerate(per_window_ms) for t in range(10, 301, 10)]


def test_a_machine_that_ran_slower_is_told_from_a_run_that_slowed_itself():
    flat = growth_by_role(life("launcher", 1, 0, lambda age: 90), WARMUP_S)
    # Window 2: the machine ran a quarter slower (the probe took 60 ms, not 48), and the run did
    # that much less with each CPU-second: no fault of the run's. Window 4: the run slowed itself.
    slower_machine = (240, 400.0, 420.0, 2.0)
    wins = windows(cpu_snapshots([NORMAL, slower_machine, NORMAL, SLOWED, NORMAL]), [],
                   probe_ticks([48.0, 60.0, 48.0, 48.0, 48.0]))
    cpu = cpu_steadiness(wins, 150)
    assert cpu["by_machine_speed"] and cpu["median_probe_ms"] == 48.0
    assert wins[1]["machine_speed"] == 0.8 and wins[1]["env_steps_per_own_cpu_s"] == 180.0
    assert wins[1]["env_steps_per_own_cpu_s_at_speed"] == 225.0 and wins[1]["cpu_steady"]
    assert cpu["unsteady_windows"] == [3]
    goals = judge(flat, steadiness(wins, 150), passing_totals(), WARMUP_S, cpu)
    (line,) = [g for g in goals if g["goal"].startswith("env steps per own CPU-second at the machine speed")]
    assert line["verdict"] == "FAIL" and "the machine's speed 0.80-1.00 of its median" in line["measured"]
    # Without a probe in every judged window the figure is taken as measured.
    partly = windows(cpu_snapshots([NORMAL, slower_machine, NORMAL]), [], probe_ticks([48.0]))
    assert not cpu_steadiness(partly, 150)["by_machine_speed"] and partly[1]["probe_ms"] is None


def test_cpu_columns_render():
    roles = growth_by_role(life("launcher", 1, 0, lambda age: 90), WARMUP_S)
    wins = windows(cpu_snapshots([NORMAL, CROWDED, NORMAL]), [], probe_ticks([48.0, 48.0, 48.0]))
    steady, cpu = steadiness(wins, 150), cpu_steadiness(wins, 150)
    totals = {**passing_totals(), "chunks_used": 5990.0, "episodes_archived": 8000}
    text = block(900, roles, wins[1], totals, [])
    assert "load 2.00 -> 7.50, own 267.0 CPU s of 580.0 busy (others 52%), 224.7 env steps per own CPU-s" in text
    goals = judge(roles, steady, totals, WARMUP_S, cpu)
    result = {"summary": {**totals, "minutes_run": 15.0, "warmup_s": WARMUP_S, "verdict": overall(goals)},
              "goals": goals, "notes": unsteady_notes(wins), "windows": wins, "roles": roles,
              "steadiness": steady, "cpu_steadiness": cpu, "faults": [], "settings": {"minutes": 15}}
    summary = summary_text(result)
    assert "unsteady windows:" in summary and "other processes used 52% of the CPU" in summary
    md = markdown(result, provenance())
    assert "| # | from s | to s | env steps/s | ratio | env steps per own CPU-s |" in md
    assert ("| 2 | 300.0 | 600.0 | 200.0 | 0.667 | 224.72 | 0.999 | 267.0 | 48.0 | 1.000 | 224.72 | 0.999 | 580.0 | "
            "52% | 2.00 | 7.50 |") in md
    assert "- window 2 (300-600 s) slow" in md


def test_a_launch_that_refuses_to_start_says_why_not_just_no_training(tmp_path: Path) -> None:
    # An earlier soak's run left in --dir: the launcher refuses at once, and the soak must
    # pass its reason on instead of waiting 240 s and blaming the process logs.
    import pytest

    from benchmarks.reliability.faults import watched_launch

    (tmp_path / "soak").mkdir()
    (tmp_path / "soak" / "metrics.csv").write_text("update\n1\n")
    config = str(Path(__file__).resolve().parents[1] / "deploy/configs/smoke.toml")
    with pytest.raises(RuntimeError, match=r"(?s)launcher exited with 78.*already holds a run"):
        with watched_launch(config, tmp_path, "soak", 1.0):
            pass


def test_cpu_per_env_step_is_told_by_role():
    def cpu_life(name, pid, born_s, died_s, ms_per_step):
        """Samples every 10 s of a process that uses ms_per_step(t) CPU ms per env step at 100 steps/s."""
        rows, cpu = [], 0.0
        for t in range(int(born_s), int(died_s) + 1, 10):
            rows.append({"t_s": float(t), "name": name, "pid": pid, "cpu_s": cpu})
            cpu += ms_per_step(t) * 100 * 10 / 1e3
        return rows

    # The learner's cost per step doubles in window 2; actor0 is killed at 300 s and restarted.
    samples = (cpu_life("learner", 2, 0, 600, lambda t: 1.0 if t < 300 else 2.0)
               + cpu_life("actor0", 3, 0, 300, lambda t: 2.5) + cpu_life("actor0", 4, 310, 600, lambda t: 2.5))
    wins = windows(snapshots([100, 100]), [])
    role_cpu_per_step(samples, wins)
    assert wins[0]["cpu_ms_per_env_step"] == {"learner": 1.0, "actor0": 2.5}
    assert wins[1]["cpu_ms_per_env_step"]["learner"] == 2.0
    # The restarted actor0 counts from its first sample (310 s): 290 s of its 300 s window.
    assert wins[1]["cpu_ms_per_env_step"]["actor0"] == round(2.5 * 290 / 300, 3)
