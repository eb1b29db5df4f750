"""The soak's judgement and its reports: pure functions of the figures a soak recorded
(benchmarks/reliability/soak.py runs it; tests/test_soak.py checks these on synthetic
figures), so that ``soak --rebuild`` makes a report again from its JSON alone."""

from __future__ import annotations

import statistics
from collections import defaultdict
from typing import Any

from deploy.ledger import ACTOR_TERMS, CHECKS, LEARNER_TERMS

RSS_GROWTH_LIMIT_MB = 50.0  # a goal: growth after warm-up under this, per role
FD_GROWTH_LIMIT = 10  # "flat": a Zenoh link or a log file more is not a leak, one per fault would be
STEADY_WITHIN = 0.20  # a goal: each window within 20% of the median
OTHERS_LOADED = 0.25  # a window whose other processes used more of the busy CPU than this was loaded by them
ROLES = ("launcher", "detector", "learner", "actor0", "actor1")


# --- the judgement (pure: tests/test_soak.py) --------------------------------------------------
def growth_by_process(samples: list[dict[str, Any]], warmup_s: float) -> list[dict[str, Any]]:
    """Per process (name, pid): its latest RSS and descriptors, and their growth from its first
    sample at ``warmup_s`` of age or older to its latest (None until it has two such samples)."""
    lives: dict[tuple[str, int], list[dict[str, Any]]] = defaultdict(list)
    for s in samples:
        lives[(s["name"], s["pid"])].append(s)
    out = []
    for (name, pid), rows in lives.items():
        rows.sort(key=lambda s: s["t_s"])
        warm = [s for s in rows if s["age_s"] >= warmup_s]
        base, last = (warm[0] if len(warm) >= 2 else None), rows[-1]
        out.append({
            "name": name, "pid": pid, "first_t_s": rows[0]["t_s"], "last_t_s": last["t_s"],
            "rss_mb": last["rss_mb"], "fds": last["fds"],
            "rss_growth_mb": None if base is None else round(last["rss_mb"] - base["rss_mb"], 2),
            "fd_growth": None if base is None else last["fds"] - base["fds"],
            "measured_s": 0.0 if base is None else round(last["age_s"] - base["age_s"], 1),
        })
    return sorted(out, key=lambda p: p["first_t_s"])


def role_order(name: str) -> tuple[int, str]:
    return (ROLES.index(name) if name in ROLES else len(ROLES), name)


def growth_by_role(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, dict[str, Any]]:
    """Per role: the current process's figures, and the largest growth of any of its processes."""
    processes_seen = growth_by_process(samples, warmup_s)
    roles: dict[str, dict[str, Any]] = {}
    for name in sorted({p["name"] for p in processes_seen}, key=role_order):
        lives = [p for p in processes_seen if p["name"] == name]
        current = max(lives, key=lambda p: p["last_t_s"])
        measured = [p for p in lives if p["rss_growth_mb"] is not None]
        worst_rss = max(measured, key=lambda p: p["rss_growth_mb"], default={})
        worst_fds = max(measured, key=lambda p: p["fd_growth"], default={})
        roles[name] = {
            "processes": len(lives), "processes_past_warmup": len(measured),
            "pid": current["pid"], "rss_mb": current["rss_mb"], "rss_growth_mb": current["rss_growth_mb"],
            "fds": current["fds"], "fd_growth": current["fd_growth"],
            "max_rss_growth_mb": worst_rss.get("rss_growth_mb"), "max_rss_growth_pid": worst_rss.get("pid"),
            "max_rss_growth_over_s": worst_rss.get("measured_s"), "max_fd_growth": worst_fds.get("fd_growth"),
            "longest_measured_s": max((p["measured_s"] for p in measured), default=0.0),
        }
    return roles


def window_cpu(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """What the machine did between two snapshots: load at each end, CPU seconds of the run's
    processes, the machine's busy CPU seconds and the share of them other processes used
    (busy less the run's and this script's), env steps per own CPU-second. None where a
    snapshot lacks a figure; no own CPU where the run's sum did not grow."""
    def delta(key: str, digits: int = 1) -> float | None:
        if before.get(key) is None or after.get(key) is None:
            return None
        return round(after[key] - before[key], digits)

    own, busy, harness = delta("run_cpu_s"), delta("machine_busy_cpu_s"), delta("harness_cpu_s")
    own = own if own is not None and own > 0 else None
    others = None if own is None or not busy else max(0.0, busy - own - (harness or 0.0)) / busy
    steps = after["env_steps"] - before["env_steps"]
    return {"load1_start": before.get("load1"), "load1_end": after.get("load1"), "own_cpu_s": own,
            "machine_busy_cpu_s": busy, "harness_cpu_s": harness, "machine_steal_cpu_s": delta("machine_steal_cpu_s"),
            "others_cpu_share": None if others is None else round(others, 3),
            "env_steps_per_own_cpu_s": None if own is None else round(steps / own, 2)}


def window_probe_ms(ticks: list[dict[str, Any]], before: dict[str, Any], after: dict[str, Any]) -> float | None:
    """The median machine probe (machine_probe_ms) of the ticks in a window, None without any."""
    probes = [t["probe_ms"] for t in ticks if before["t_s"] < t["t_s"] <= after["t_s"] and t.get("probe_ms")]
    return round(statistics.median(probes), 3) if probes else None


def window_episodes(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """What the episodes finished in a window were like: their mean length and the shares that
    succeeded and touched an object (None without such figures, or without an episode)."""
    if any(k not in s for s in (before, after) for k in ("episode_steps", "episodes_succeeded", "episodes_touched")):
        return {"episodes": None, "mean_episode_length": None, "success_rate": None, "touch_rate": None}
    n = after["episodes_finished"] - before["episodes_finished"]
    def per_episode(key: str, digits: int) -> float | None:
        return round((after[key] - before[key]) / n, digits) if n > 0 else None
    return {"episodes": int(n), "mean_episode_length": per_episode("episode_steps", 1),
            "success_rate": per_episode("episodes_succeeded", 3), "touch_rate": per_episode("episodes_touched", 3)}


def windows(snapshots: list[dict[str, Any]], faults: list[dict[str, Any]],
            ticks: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Throughput between consecutive snapshots, what the machine did meanwhile (with
    ``ticks``: the median machine probe of the window's ticks), what the episodes were like,
    and the faults injected in each window."""
    out = []
    for before, after in zip(snapshots, snapshots[1:]):
        span = after["t_s"] - before["t_s"]
        if span <= 0:
            continue
        rate = {k: (after[k] - before[k]) / span for k in ("env_steps", "samples_trained", "updates")}
        out.append({"n": len(out) + 1, "from_s": before["t_s"], "to_s": after["t_s"],
                    "env_steps_per_s": round(rate["env_steps"], 2),
                    "samples_trained_per_s": round(rate["samples_trained"], 2),
                    "updates_per_s": round(rate["updates"], 3), **window_cpu(before, after),
                    **window_episodes(before, after), "probe_ms": window_probe_ms(ticks or [], before, after),
                    "faults": [f["name"] for f in faults if before["t_s"] <= f["t_s"] < after["t_s"]]})
    return out


def role_cpu_per_step(samples: list[dict[str, Any]], wins: list[dict[str, Any]]) -> None:
    """Each window's CPU ms per env step by role (``cpu_ms_per_env_step``), from the
    processes' own CPU samples: a run that slows itself shows it in one role (the learner
    whose metrics file grew, 16 December), a machine that runs slower in every role at once.
    A process's CPU counts from its last sample before the window (or its first) to its last
    in it; a killed one's seconds after its last sample are missing, and the launcher's is
    its own, not its reaped children's."""
    lives: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
    for s in samples:
        lives[(s["name"], s["pid"])].append((s["t_s"], s["cpu_s"]))
    for w in wins:
        steps = w["env_steps_per_s"] * (w["to_s"] - w["from_s"])
        used: dict[str, float] = defaultdict(float)
        for (name, _), rows in lives.items():
            inside = [c for t, c in rows if w["from_s"] < t <= w["to_s"]]
            if inside:
                before = [c for t, c in rows if t <= w["from_s"]]
                used[name] += inside[-1] - (before[-1] if before else min(inside))
        w["cpu_ms_per_env_step"] = ({name: round(used[name] / steps * 1e3, 3) for name in sorted(used, key=role_order)}
                                    if steps > 0 else {})


def steadiness(wins: list[dict[str, Any]], min_span_s: float) -> dict[str, Any]:
    """Each window's env steps/s against the median of the windows judged (those at least
    ``min_span_s`` long; a short last window is shown, not judged). Marks each window."""
    judged = [w for w in wins if w["to_s"] - w["from_s"] >= min_span_s]
    median = statistics.median(w["env_steps_per_s"] for w in judged) if judged else 0.0
    for w in wins:
        w["ratio_to_median"] = round(w["env_steps_per_s"] / median, 3) if median > 0 else None
        w["judged"] = w in judged
        w["steady"] = w["ratio_to_median"] is not None and abs(w["ratio_to_median"] - 1) <= STEADY_WITHIN
    unsteady = [i for i, w in enumerate(wins) if w["judged"] and not w["steady"]]
    ratios = [w["ratio_to_median"] for w in judged if w["ratio_to_median"] is not None]
    return {"windows_judged": len(judged), "median_env_steps_per_s": round(median, 2),
            "lowest_ratio": min(ratios, default=None), "highest_ratio": max(ratios, default=None),
            "unsteady_windows": unsteady}


def cpu_steadiness(wins: list[dict[str, Any]], min_span_s: float) -> dict[str, Any]:
    """As steadiness, on env steps per CPU-second of the run's own processes: a run that
    slowed itself does less per CPU-second; one that other jobs crowded out gets fewer
    CPU-seconds but does as much with each. Where every judged window has a machine probe,
    each window's figure is taken at the machine's median speed (times its probe's CPU time
    over the median probe's): a CPU-second of a machine running slower does less work, for
    the run and the probe alike. Windows without CPU figures are not judged."""
    judged = [w for w in wins if w["to_s"] - w["from_s"] >= min_span_s and w.get("env_steps_per_own_cpu_s")]
    by_speed = bool(judged) and all(w.get("probe_ms") for w in judged)
    probe_median = statistics.median(w["probe_ms"] for w in judged) if by_speed else None
    for w in wins:
        per_cpu = w.get("env_steps_per_own_cpu_s")
        speed_known = by_speed and per_cpu and w.get("probe_ms")
        w["machine_speed"] = round(probe_median / w["probe_ms"], 3) if speed_known else None
        w["env_steps_per_own_cpu_s_at_speed"] = round(per_cpu * w["probe_ms"] / probe_median, 2) if speed_known else None
    figure = "env_steps_per_own_cpu_s_at_speed" if by_speed else "env_steps_per_own_cpu_s"
    median = statistics.median(w[figure] for w in judged) if judged else 0.0
    for w in wins:
        value = w.get(figure)
        w["cpu_ratio_to_median"] = round(value / median, 3) if median > 0 and value else None
        w["cpu_judged"] = w in judged
        w["cpu_steady"] = w["cpu_ratio_to_median"] is not None and abs(w["cpu_ratio_to_median"] - 1) <= STEADY_WITHIN
    ratios = [w["cpu_ratio_to_median"] for w in judged]
    speeds = [w["machine_speed"] for w in judged if w.get("machine_speed")]
    return {"windows_judged": len(judged), "median_env_steps_per_own_cpu_s": round(median, 2),
            "by_machine_speed": by_speed, "median_probe_ms": probe_median,
            "slowest_machine": min(speeds, default=None), "fastest_machine": max(speeds, default=None),
            "lowest_ratio": min(ratios, default=None), "highest_ratio": max(ratios, default=None),
            "unsteady_windows": [i for i, w in enumerate(wins) if w["cpu_judged"] and not w["cpu_steady"]]}


def unsteady_notes(wins: list[dict[str, Any]]) -> list[str]:
    """For each judged window unsteady by wall clock or per own CPU-second: slow or fast, and
    whether other processes used more than OTHERS_LOADED of the machine's busy CPU in it."""
    notes = []
    for w in wins:
        wall_off = w.get("judged") and not w.get("steady")
        cpu_off = w.get("cpu_judged") and not w.get("cpu_steady")
        if not (wall_off or cpu_off):
            continue
        ratio, cpu_ratio = w.get("ratio_to_median"), w.get("cpu_ratio_to_median")
        head = f"window {w['n']} ({w['from_s']:.0f}-{w['to_s']:.0f} s)"
        if wall_off and ratio is not None:
            head += f" {'slow' if ratio < 1 else 'fast'}: {ratio:.2f} of the median env steps/s"
        else:
            head += " steady by wall clock"
        head += "" if cpu_ratio is None else f", {cpu_ratio:.2f} of the median env steps per own CPU-second"
        share = w.get("others_cpu_share")
        if share is None:
            notes.append(f"{head}; no CPU figures")
            continue
        used = (f"other processes used {share:.0%} of the CPU" if share > OTHERS_LOADED else
                f"other processes used only {share:.0%} of the CPU")
        load = ("" if w.get("load1_start") is None or w.get("load1_end") is None
                else f" (load {w['load1_start']:.1f} -> {w['load1_end']:.1f})")
        notes.append(f"{head}; {used}{load}")
    return notes


def goal(text: str, measured: str, passed: bool | None, why_not_judged: str = "",
         counts: bool = True) -> dict[str, Any]:
    """One line of the judgement; ``counts=False``: shown, judged, but not part of the verdict."""
    verdict = "not judged" if passed is None else "pass" if passed else "FAIL"
    line: dict[str, Any] = {"goal": text, "measured": measured if passed is not None else why_not_judged,
                            "verdict": verdict}
    if not counts:
        line["counts"] = False
    return line


def growth_goals(roles: dict[str, dict[str, Any]], warmup_s: float) -> list[dict[str, Any]]:
    """Memory and descriptors per role; a role none of whose processes got past warm-up is not judged."""
    goals = []
    for name, r in roles.items():
        if r["max_rss_growth_mb"] is None:
            goals.append(goal(f"{name}: RSS and FDs flat after warm-up", "", None,
                              f"no process lived {warmup_s:.0f} s plus two samples"))
            continue
        goals.append(goal(f"{name}: RSS growth after warm-up < {RSS_GROWTH_LIMIT_MB:.0f} MB",
                          f"max {r['max_rss_growth_mb']:+.1f} MB (pid {r['max_rss_growth_pid']}, over "
                          f"{r['max_rss_growth_over_s'] / 60:.1f} min; {r['processes_past_warmup']} of "
                          f"{r['processes']} processes measured)",
                          r["max_rss_growth_mb"] < RSS_GROWTH_LIMIT_MB))
        goals.append(goal(f"{name}: FD growth after warm-up <= {FD_GROWTH_LIMIT}",
                          f"max {r['max_fd_growth']:+d}", r["max_fd_growth"] <= FD_GROWTH_LIMIT))
    return goals


def judge(roles: dict[str, dict[str, Any]], steady: dict[str, Any], totals: dict[str, Any],
          warmup_s: float, cpu_steady: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every goal of the soak, pass / FAIL / not judged. Throughput is judged per own
    CPU-second (``cpu_steady``): a run that slowed itself does less with each CPU-second, one
    that other jobs crowded out gets fewer of them. The wall-clock steadiness is shown beside
    it, not in the verdict; without CPU figures (an older soak's) it is the verdict."""
    goals = growth_goals(roles, warmup_s)
    by_cpu = cpu_steady is not None and cpu_steady["windows_judged"] >= 2
    wall = f"env steps/s within {STEADY_WITHIN:.0%} of the median window" + (" (not in the verdict)" if by_cpu else "")
    if steady["windows_judged"] < 2:
        goals.append(goal(wall, "", None, "fewer than 2 full windows", counts=not by_cpu))
    else:
        goals.append(goal(wall, f"{steady['windows_judged']} windows, median {steady['median_env_steps_per_s']:.1f}, "
                          f"ratios {steady['lowest_ratio']:.2f}-{steady['highest_ratio']:.2f}",
                          not steady["unsteady_windows"], counts=not by_cpu))
    if cpu_steady is not None:
        text = (f"env steps per own CPU-second{' at the machine speed' if cpu_steady.get('by_machine_speed') else ''} "
                f"within {STEADY_WITHIN:.0%} of the median window")
        if not by_cpu:
            goals.append(goal(text, "", None, "fewer than 2 full windows with CPU figures", counts=False))
        else:
            goals.append(goal(text, f"{cpu_steady['windows_judged']} windows, median "
                              f"{cpu_steady['median_env_steps_per_own_cpu_s']:.1f}, ratios "
                              f"{cpu_steady['lowest_ratio']:.2f}-{cpu_steady['highest_ratio']:.2f}"
                              + (f" (the machine's speed {cpu_steady['slowest_machine']:.2f}-"
                                 f"{cpu_steady['fastest_machine']:.2f} of its median)"
                                 if cpu_steady.get("slowest_machine") else ""),
                              not cpu_steady["unsteady_windows"]))
    injected, survived = totals["faults_injected"], totals["faults_survived"]
    goals.append(goal("every fault survived", f"{survived} of {injected}", injected > 0 and survived == injected))
    goals.append(goal("0 accepted chunks lost", f"{totals['chunks_lost']:.0f} lost of "
                      f"{totals['chunks_accepted']:.0f} accepted", totals["chunks_lost"] == 0))
    if "ledger_holds" in totals:
        goals.append(goal("the chunk ledger reconciles, per actor and in total",
                          "; ".join(f"{k.removeprefix('ledger_').replace('_', ' ')} {totals[k]}"
                                    for k in LEDGER_CHECKS), bool(totals["ledger_holds"])))
    goals.append(goal("0 finished episodes lost", f"{totals['episodes_lost']} lost of "
                      f"{totals['episodes_finished']} finished", totals["episodes_lost"] == 0))
    return goals


LEDGER_CHECKS = tuple(f"ledger_{name}" for name in CHECKS)


def ledger_counts(ledger: dict[str, Any]) -> dict[str, Any]:
    """The summary's chunk counts from the reconciled ledger (deploy/ledger.py), by identity:
    accepted is every chunk some learner took in, lost those taken in that no learner settled
    and no actor still held or gave up; the Stats-based counts beside them are a second view."""
    total = ledger["total"]
    return {
        "chunks_accepted": ledger["taken_in"],
        "chunks_lost": ledger["checks"]["lost"],
        **{f"ledger_{term}": total[term] for term in (*ACTOR_TERMS, *LEARNER_TERMS)},
        **{f"ledger_{name}": n for name, n in ledger["checks"].items()},
        "ledger_holds": ledger["holds"],
    }


def overall(goals: list[dict[str, Any]]) -> str:
    verdicts = {g["verdict"] for g in goals if g.get("counts", True)}
    return "FAIL" if "FAIL" in verdicts else "INCOMPLETE" if "not judged" in verdicts else "PASS"


def episodes_lost(finished: set[tuple], archived: set[tuple]) -> dict[str, Any]:
    """Episodes announced finished that the archive lacks, by identity (so an announcement the
    soak missed cannot hide a loss), and archived ones it did not hear announced."""
    lost = sorted(finished - archived)
    return {"episodes_lost": len(lost), "episodes_lost_first": [list(k) for k in lost[:10]],
            "episodes_archived_unannounced": len(archived - finished)}


def combine_bursts(bursts: list[dict[str, Any]]) -> dict[str, Any]:
    """fuzz's reports of several bursts as one: counts added, checks held by all."""
    out: dict[str, Any] = {}
    for burst in bursts:
        for k, v in burst.items():
            out[k] = (out.get(k, True) and v) if isinstance(v, bool) else out.get(k, 0) + v
    return out


# --- printing ------------------------------------------------------------------------------------
def signed(value: float | None, unit: str = "") -> str:
    return "warming" if value is None else f"{value:+.1f}{unit}" if isinstance(value, float) else f"{value:+d}"


def shown(value: float | None, form: str = ".1f") -> str:
    return "-" if value is None else format(value, form)


def cpu_line(w: dict[str, Any]) -> str:
    """A window's load and CPU figures, one line."""
    return (f"load {shown(w.get('load1_start'), '.2f')} -> {shown(w.get('load1_end'), '.2f')}, "
            f"own {shown(w.get('own_cpu_s'))} CPU s of {shown(w.get('machine_busy_cpu_s'))} busy "
            f"(others {shown(w.get('others_cpu_share'), '.0%')}), "
            f"{shown(w.get('env_steps_per_own_cpu_s'))} env steps per own CPU-s, machine probe "
            f"{shown(w.get('probe_ms'))} CPU ms")


def block(t_s: float, roles: dict[str, dict[str, Any]], window: dict[str, Any] | None,
          totals: dict[str, float], faults: list[dict[str, Any]]) -> str:
    """What is printed every report interval and at the end."""
    lines = [f"--- soak at {t_s:.0f} s" + (f" (window {window['n']}: {window['from_s']:.0f}-{window['to_s']:.0f} s)"
                                           if window else "")]
    lines.append(f"  {'role':<9} {'pid':>8} {'RSS MB':>8} {'growth this/max MB':>20} {'FDs':>5} "
                 f"{'growth this/max':>16} {'procs':>5}")
    for name, r in roles.items():
        mem = f"{signed(r['rss_growth_mb'])} / {signed(r['max_rss_growth_mb'])}"
        fds = f"{signed(r['fd_growth'])} / {signed(r['max_fd_growth'])}"
        lines.append(f"  {name:<9} {r['pid']:>8} {r['rss_mb']:>8.1f} {mem:>20} {r['fds']:>5} {fds:>16} "
                     f"{r['processes']:>5}")
    if window:
        lines.append(f"  throughput  {window['env_steps_per_s']:.1f} env steps/s, {window['samples_trained_per_s']:.1f} "
                     f"samples trained/s, {window['updates_per_s']:.2f} updates/s")
        lines.append(f"  cpu         {cpu_line(window)}")
        if window.get("episodes") is not None:
            lines.append(f"  its episodes {window['episodes']}, mean length {shown(window['mean_episode_length'])}, "
                         f"success {shown(window['success_rate'], '.2f')}, touched {shown(window['touch_rate'], '.2f')}")
    lines.append(f"  chunks      accepted {totals['chunks_accepted']:.0f}, used {totals['chunks_used']:.0f}, "
                 f"lost {totals['chunks_lost']:.0f}")
    lines.append(f"  episodes    finished {totals['episodes_finished']:.0f}, archived {totals['episodes_archived']:.0f}")
    done = [f for f in faults if f["survived"] is not None]
    lines.append(f"  faults      injected {len(faults)}, survived {sum(bool(f['survived']) for f in done)}, "
                 f"recovering {len(faults) - len(done)}")
    return "\n".join(lines)


def summary_text(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [f"\n=== soak summary: {s['minutes_run']:.1f} min, {s['faults_injected']} faults, "
             f"warm-up {s['warmup_s']:.0f} s of each process's life ==="]
    lines.append("  throughput windows (#, env steps/s and its ratio to the median, env steps per own "
                 "CPU-s and its ratio; * = not within 20%, (short) = not judged; load, own and busy CPU s, "
                 "others' share of the busy CPU; faults):")
    for w in result["windows"]:
        mark = "" if not w["judged"] else "" if w["steady"] else " *"
        cpu_mark = "" if not w.get("cpu_judged") else "" if w.get("cpu_steady") else " *"
        span = f"{w['from_s']:.0f}-{w['to_s']:.0f} s"
        lines.append(f"    {w.get('n', ''):>2} {span:>13}  {w['env_steps_per_s']:7.1f}  "
                     f"{w['ratio_to_median'] or 0:5.2f}{mark:2}  {shown(w.get('env_steps_per_own_cpu_s')):>6}  "
                     f"{w.get('cpu_ratio_to_median') or 0:5.2f}{cpu_mark:2}{'' if w['judged'] else ' (short)'}  "
                     f"load {shown(w.get('load1_start'), '.1f')}->{shown(w.get('load1_end'), '.1f')}  "
                     f"cpu {shown(w.get('own_cpu_s'), '.0f')}/{shown(w.get('machine_busy_cpu_s'), '.0f')} s  "
                     f"others {shown(w.get('others_cpu_share'), '.0%')}  {', '.join(w['faults']) or '-'}")
    width = max(len(g["goal"]) for g in result["goals"])
    lines.append("  goals:")
    lines += [f"    {'[' + g['verdict'] + ']':<12} {g['goal']:<{width}}  {g['measured']}" for g in result["goals"]]
    notes = result.get("notes", [])
    if notes:
        lines.append("  unsteady windows:")
        lines += [f"    {note}" for note in notes]
    lines.append(f"  verdict: {s['verdict']}")
    return "\n".join(lines)


def raw_cpu_ratio(w: dict[str, Any], result: dict[str, Any]) -> str:
    """A window's env steps per own CPU-second over the windows' median, not taken at the
    machine's speed (what ``cpu_ratio_to_median`` is when no window had a probe)."""
    steady = result.get("cpu_steadiness", {})
    if not steady.get("by_machine_speed"):
        return shown(w.get("cpu_ratio_to_median"), ".3f")
    judged = [x["env_steps_per_own_cpu_s"] for x in result["windows"] if x.get("cpu_judged")]
    value = w.get("env_steps_per_own_cpu_s")
    return shown(value / statistics.median(judged) if judged and value else None, ".3f")


def md_table(headers: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines + [""]


def markdown(result: dict[str, Any], prov: dict[str, Any]) -> str:
    """The report for results/soak/ (goals, roles, windows, faults, the counts), from a run's
    figures and the provenance they were recorded with (``--rebuild`` makes it again)."""
    s = result["summary"]
    machine = prov["machine"]
    lines = [f"# Soak: {s['minutes_run']:.0f} minutes under faults", "",
             f"{prov['date']}, commit {prov['commit'][:12]}{' (dirty)' if prov['dirty'] else ''}, "
             f"{machine['host']} ({machine['cpu_count']} CPUs), load average at the end "
             f"{', '.join(f'{x:.2f}' for x in prov['load_average'])}. `{prov['command']}`", "",
             f"Verdict: **{s['verdict']}**", "", "## Settings", ""]
    lines += [f"- {k}: `{v}`" for k, v in result["settings"].items()] + ["", "## Goals", ""]
    lines += md_table(["goal", "measured", "verdict"], [[g["goal"], g["measured"], g["verdict"]] for g in result["goals"]])
    if result.get("notes"):
        lines += ["Unsteady windows (by wall clock or per own CPU-second; \"the CPU\" is the machine's busy "
                  "CPU in the window):", ""] + [f"- {note}" for note in result["notes"]] + [""]
    lines += ["## Memory and descriptors per role", "",
              f"Growth is each process's, from its first sample at {s['warmup_s']:.0f} s of its life to its last; "
              "a restarted role is a new process.", ""]
    lines += md_table(
        ["role", "processes (past warm-up)", "current RSS MB", "its growth MB", "max growth MB", "over min",
         "current FDs", "its growth", "max FD growth"],
        [[name, f"{r['processes']} ({r['processes_past_warmup']})", f"{r['rss_mb']:.1f}", signed(r["rss_growth_mb"]),
          signed(r["max_rss_growth_mb"]),
          "-" if r["max_rss_growth_over_s"] is None else f"{r['max_rss_growth_over_s'] / 60:.1f}", r["fds"],
          signed(r["fd_growth"]), signed(r["max_fd_growth"])] for name, r in result["roles"].items()])
    cpu_median = result.get("cpu_steadiness", {}).get("median_env_steps_per_own_cpu_s")
    by_speed = " (at the machine's median speed)" if result.get("cpu_steadiness", {}).get("by_machine_speed") else ""
    lines += ["## Throughput windows", "", f"Median {result['steadiness']['median_env_steps_per_s']} env steps/s "
              f"and {shown(cpu_median)} env steps per own CPU-second{by_speed} over the judged windows (at least half a "
              "report interval long). Own CPU s: the launcher's and its roles' (each live process's utime+stime "
              "plus its reaped children's, so a role restarted in the window counts whole); busy CPU s: the "
              "machine's (/proc/stat); others: the share of the busy CPU neither the run nor the soak script "
              "used; load: the 1-minute load average at the window's start and end; episodes: those finished in "
              "the window, their mean length and the shares that succeeded and touched an object; probe ms: the "
              "median CPU time of the soak's fixed piece of work in the window (`machine_probe_ms`), and the "
              "machine's speed, the median probe over the window's; at speed: env steps per own CPU-second "
              "over that speed, what the steadiness per own CPU-second judges when every window has a probe.", ""]
    lines += md_table(
        ["#", "from s", "to s", "env steps/s", "ratio", "env steps per own CPU-s", "ratio (CPU)", "own CPU s",
         "probe ms", "machine speed", "at speed", "ratio (at speed)", "busy CPU s", "others", "load start", "load end", "samples trained/s",
         "updates/s", "episodes",
         "mean length", "success", "touched", "faults injected", "judged"],
        [[w.get("n", ""), w["from_s"], w["to_s"], w["env_steps_per_s"], w["ratio_to_median"],
          shown(w.get("env_steps_per_own_cpu_s"), ".2f"), raw_cpu_ratio(w, result), shown(w.get("own_cpu_s")),
          shown(w.get("probe_ms")), shown(w.get("machine_speed"), ".3f"),
          shown(w.get("env_steps_per_own_cpu_s_at_speed"), ".2f"),
          shown(w.get("cpu_ratio_to_median"), ".3f") if result.get("cpu_steadiness", {}).get("by_machine_speed") else "-", shown(w.get("machine_busy_cpu_s")), shown(w.get("others_cpu_share"), ".0%"),
          shown(w.get("load1_start"), ".2f"), shown(w.get("load1_end"), ".2f"), w["samples_trained_per_s"],
          w["updates_per_s"], shown(w.get("episodes"), "d"), shown(w.get("mean_episode_length")),
          shown(w.get("success_rate"), ".2f"), shown(w.get("touch_rate"), ".2f"), ", ".join(w["faults"]) or "-",
          "yes" if w["judged"] else "no (short)"]
         for w in result["windows"]])
    wins = result["windows"]
    if result.get("samples") and not any("cpu_ms_per_env_step" in w for w in wins):
        wins = [dict(w) for w in wins]  # a soak from before the figure: it comes from the samples alone
        role_cpu_per_step(result["samples"], wins)
    by_role = [w for w in wins if w.get("cpu_ms_per_env_step")]
    if by_role:
        names = sorted({n for w in by_role for n in w["cpu_ms_per_env_step"]}, key=role_order)
        lines += ["CPU ms per env step by role, from each process's own CPU samples (a killed process's seconds "
                  "after its last sample are missing; the launcher's own, not its reaped children's): a run that "
                  "slows itself shows it in one role, a machine that runs slower in all of them.", ""]
        lines += md_table(["#", *names, "machine speed"],
                          [[w.get("n", ""), *(shown(w["cpu_ms_per_env_step"].get(n), ".3f") for n in names),
                            shown(w.get("machine_speed"), ".3f")] for w in by_role])
    lines += ["## Faults", ""]
    lines += md_table(["#", "fault", "at s", "noticed after s", "judged at s", "survived"],
                      [[f["n"], f["name"], f["t_s"], f.get("noticed_s", "-"), f.get("judged_t_s", "-"),
                        f["survived"]] for f in result["faults"]])
    if "ledger" in result:
        lines += ["## Chunk ledger", "", "Every chunk by identity (actor, actor process, sequence), from the "
                  "processes' ledger files (`gcrl inspect RUN_DIR --ledger`): sent = acknowledged + in flight at "
                  "stop + given up; received (every arrival) = used + dropped stale + duplicates + unsettled at a "
                  "learner's end (waiting in a killed learner's batch: resent to its successor).", ""]
        rows = [*((f"actor{a}", r) for a, r in result["ledger"]["actors"].items()), ("total", result["ledger"]["total"])]
        lines += md_table(["", *ACTOR_TERMS, "holds", *LEARNER_TERMS, "holds "],
                          [[name, *(r[t] for t in ACTOR_TERMS), r["actor_side_holds"], *(r[t] for t in LEARNER_TERMS),
                            r["learner_side_holds"]] for name, r in rows])
        lines += ["", "Checks by identity (0 is right): " + ", ".join(
            f"{k.replace('_', ' ')} {v}" for k, v in result["ledger"]["checks"].items()), ""]
    lines += ["## Counts", ""]
    lines += md_table(["count", "value"], [[k, v] for k, v in s.items()])
    if s.get("chunks_waiting_at_stop", 0) < 0:
        lines += ["", "`chunks_waiting_at_stop` is a Stats-based count: accepted minus used and dropped, from each "
                  "learner's last Stats (every second), so a SIGKILLed learner's last second is missing from it. "
                  "The chunk ledger above counts by identity and does not have that gap."]
    return "\n".join(lines)


