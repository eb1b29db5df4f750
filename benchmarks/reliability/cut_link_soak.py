"""A long multi-host run with a link cut every few minutes: does every cut heal, is anything lost?

The four network namespaces of ``testkit.netns`` (router | learner + detector | actor |
actor) train for ``--minutes``; every ``--cut-every-s`` one actor's link is cut for
``--cut-s`` (the two actors in turn). Per cut: whether the other actor kept sending, and how
long after the restore the cut actor's chunks reached the learner again. Every 5 s: each
role's resident memory and the learner's counts. At the end every role gets SIGTERM and must
exit 0, and the chunk ledger must reconcile with none lost. Needs root and iproute2.

    sudo .venv/bin/python -m benchmarks.reliability.cut_link_soak --minutes 20 \\
        --json results/cut_link_soak/cut_link_soak.json --out-md results/cut_link_soak/README.md

``--rebuild JSON --out-md MD`` writes the report again from its JSON (what the tests check).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.record import write_json

RECOVERY_CHUNKS = 3  # a cut actor has recovered once the learner has this many more of its chunks
MEMORY_GOAL_MB = 50.0  # a role's growth after warm-up, as the hour-long soak judges it
WARMUP_S = 120.0


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def sample(system: Any, started: float) -> dict[str, Any]:
    probe = system.probe
    return {"t": round(time.monotonic() - started, 1),
            "received": [probe.received(0), probe.received(1)],
            "version": probe.figure("learner", "version"),
            "routers": [probe.figure("actor0", "zenoh_routers"), probe.figure("actor1", "zenoh_routers")],
            "rss_mb": {name: rss_mb(system.procs[name].pid) for name in ("router", "learner", "detector",
                                                                        "actor0", "actor1")}}


def cut_once(system: Any, actor: int, cut_s: float, heal_within_s: float, started: float) -> dict[str, Any]:
    """Cut ``actor``'s link for ``cut_s``; how the other went on, and when the cut one came back."""
    probe, other = system.probe, 1 - actor
    at = time.monotonic() - started
    before = [probe.received(0), probe.received(1)]
    system.hosts.set_link(f"cpu{actor}", up=False)
    time.sleep(cut_s)
    during = [probe.received(0), probe.received(1)]
    system.hosts.set_link(f"cpu{actor}", up=True)
    restored = time.monotonic()
    recovered_after = None
    while time.monotonic() - restored < heal_within_s:
        if probe.received(actor) >= during[actor] + RECOVERY_CHUNKS:
            recovered_after = round(time.monotonic() - restored, 1)
            break
        time.sleep(0.5)
    row = {"at_s": round(at, 1), "actor": actor, "cut_s": cut_s,
           "other_sent_during_cut": during[other] - before[other],
           "recovered_after_s": recovered_after,
           "version": probe.figure("learner", "version")}
    print(f"[{at:6.0f} s] cut actor{actor} {cut_s:.0f} s: actor{other} sent {row['other_sent_during_cut']:.0f} "
          f"chunks meanwhile; actor{actor} back " + (f"{recovered_after:.1f} s after the restore"
                                                    if recovered_after is not None else
                                                    f"NOT within {heal_within_s:.0f} s"), flush=True)
    if recovered_after is None:
        row["dump"] = system.dump()[-6000:]
    return row


def memory_growth(samples: list[dict[str, Any]], warmup_s: float) -> dict[str, float | None]:
    """Each role's resident memory at the end less its first reading after warm-up, in MB."""
    after = [s for s in samples if s["t"] >= warmup_s]
    if len(after) < 2:
        return {}
    growth = {}
    for name in after[0]["rss_mb"]:
        first, last = after[0]["rss_mb"][name], after[-1]["rss_mb"][name]
        growth[name] = None if first is None or last is None else round(last - first, 1)
    return growth


def judge(result: dict[str, Any]) -> list[dict[str, Any]]:
    cuts, ledger = result["cuts"], result["ledger"]
    healed = sum(c["recovered_after_s"] is not None for c in cuts)
    others = sum(c["other_sent_during_cut"] > 0 for c in cuts)
    codes = result["exit_codes"]
    growth = [g for g in result["memory_growth_mb"].values() if g is not None]
    goals = [
        ("every cut healed: the cut actor's chunks reach the learner again", f"{healed} of {len(cuts)}",
         bool(cuts) and healed == len(cuts)),
        ("the other actor kept sending during every cut", f"{others} of {len(cuts)}", others == len(cuts)),
        ("every role stopped on SIGTERM with exit status 0", ", ".join(f"{k} {v}" for k, v in codes.items()),
         all(v == 0 for v in codes.values())),
        ("the chunk ledger reconciles, none lost", f"holds {ledger.get('holds')}, lost "
         f"{ledger.get('checks', {}).get('lost')}", bool(ledger.get("holds")) and
         ledger.get("checks", {}).get("lost") == 0),
        (f"memory flat: no role grew {MEMORY_GOAL_MB:.0f} MB after {WARMUP_S:.0f} s",
         f"largest {max(growth, default=0.0):+.1f} MB", bool(growth) and max(growth) < MEMORY_GOAL_MB),
    ]
    return [{"goal": g, "measured": m, "verdict": "PASS" if ok else "FAIL"} for g, m, ok in goals]


def markdown(record: dict[str, Any]) -> str:
    """The report, from the JSON's record alone (``--rebuild`` makes it again)."""
    f, prov = record["figures"], record["provenance"]
    s = f["settings"]
    lines = [
        "# A multi-host run with a link cut every few minutes",
        "",
        f"{f['minutes_run']:.1f} minutes across four network namespaces (router | learner + detector | actor | "
        f"actor), one actor's link cut for {s['cut_s']:.0f} s every {s['cut_every_s']:.0f} s, the actors in "
        f"turn. Made by `{prov['command']}` on {prov['date']} at commit `{prov['commit'][:10]}` "
        f"({prov['machine']['cpu_model'] or prov['machine']['cpu']}, {prov['machine']['cpu_count']} CPUs; "
        f"load average at the end {prov['load_average'][0]:.2f}). Rebuilt from `cut_link_soak.json` by "
        "`python -m benchmarks.reliability.cut_link_soak --rebuild cut_link_soak.json --out-md README.md`.",
        "",
        f"**Verdict: {f['verdict']}**",
        "",
        "| goal | measured | verdict |",
        "|---|---|---|",
        *(f"| {g['goal']} | {g['measured']} | {g['verdict']} |" for g in f["goals"]),
        "",
        "## The cuts",
        "",
        "| # | at s | actor cut | other actor's chunks during the cut | cut actor back after restore, s | "
        "learner version |",
        "|---|---|---|---|---|---|",
        *(f"| {i + 1} | {c['at_s']:.0f} | actor{c['actor']} | {c['other_sent_during_cut']:.0f} | "
          f"{'not within ' + str(int(s['heal_within_s'])) if c['recovered_after_s'] is None else c['recovered_after_s']}"
          f" | {c['version']:.0f} |" for i, c in enumerate(f["cuts"])),
        "",
        "## Memory (resident, MB)",
        "",
        "| role | first after warm-up | at the end | growth |",
        "|---|---|---|---|",
    ]
    after = [x for x in f["samples"] if x["t"] >= WARMUP_S] or f["samples"]
    for name, growth in f["memory_growth_mb"].items():
        first, last = after[0]["rss_mb"][name], after[-1]["rss_mb"][name]
        lines.append(f"| {name} | {first:.1f} | {last:.1f} | {growth:+.1f} |" if growth is not None else
                     f"| {name} | - | - | - |")
    ledger = f["ledger"]
    lines += ["", "## Chunk ledger", "", "```", ledger.get("text", "(none)"), "```", ""]
    last = f["samples"][-1] if f["samples"] else {}
    if last:
        lines += [f"At the end the learner had trained to version {last['version']:.0f} on "
                  f"{last['received'][0]:.0f} + {last['received'][1]:.0f} chunks from actor0 + actor1.", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> dict[str, Any]:
    from deploy.ledger import describe, reconcile
    from testkit.netns import System
    from testkit.poll import wait_until

    work = Path(tempfile.mkdtemp(prefix="cut-link-soak-"))
    print(f"run and logs under {work}", flush=True)
    samples, cuts = [], []
    with System(work / "run", work / "logs") as system:
        probe = system.probe
        wait_until(lambda: probe.received(0) >= 3 and probe.received(1) >= 3 and probe.figure("learner", "version") >= 3,
                   180, "both actors' chunks to reach the learner and two updates")
        started = time.monotonic()
        next_cut, turn = args.cut_every_s / 2, 1
        while time.monotonic() - started < args.minutes * 60:
            samples.append(sample(system, started))
            if time.monotonic() - started >= next_cut:
                cuts.append(cut_once(system, turn, args.cut_s, args.cut_every_s - args.cut_s - 5, started))
                next_cut += args.cut_every_s
                turn = 1 - turn
            else:
                time.sleep(5.0)
        samples.append(sample(system, started))
        minutes_run = (time.monotonic() - started) / 60
        alive = {name: system.procs[name].poll() is None for name in ("router", "learner", "detector", "actor0",
                                                                      "actor1")}
        codes = system.stop()
    try:
        ledger = reconcile(work / "run")
        ledger["text"] = describe(ledger)
    except FileNotFoundError as exc:
        ledger = {"holds": False, "checks": {}, "text": str(exc)}
    figures = {"settings": {"minutes": args.minutes, "cut_every_s": args.cut_every_s, "cut_s": args.cut_s,
                            "heal_within_s": args.cut_every_s - args.cut_s - 5, "work_dir": str(work)},
               "minutes_run": round(minutes_run, 2), "alive_at_end": alive, "exit_codes": codes, "cuts": cuts,
               "samples": samples, "memory_growth_mb": memory_growth(samples, WARMUP_S),
               "ledger": {k: v for k, v in ledger.items() if k in ("holds", "checks", "total", "actors",
                                                                  "processes", "text")}}
    figures["goals"] = judge(figures)
    figures["verdict"] = "PASS" if all(g["verdict"] == "PASS" for g in figures["goals"]) else "FAIL"
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--cut-every-s", type=float, default=120.0)
    parser.add_argument("--cut-s", type=float, default=10.0)
    parser.add_argument("--json", default="")
    parser.add_argument("--out-md", default="")
    parser.add_argument("--rebuild", default="", help="a JSON this wrote: write --out-md from it, run nothing")
    args = parser.parse_args(argv)
    if args.rebuild:
        record = json.loads(Path(args.rebuild).read_text())
    else:
        figures = run(args)
        for goal in figures["goals"]:
            print(f"{goal['verdict']}: {goal['goal']}: {goal['measured']}")
        print(figures["ledger"].get("text", ""))
        if not args.json:
            return 0 if figures["verdict"] == "PASS" else 1
        write_json(args.json, "cut_link_soak", figures)
        record = json.loads(Path(args.json).read_text())
    if args.out_md:
        Path(args.out_md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out_md).write_text(markdown(record) + "\n")
        print(f"wrote {args.out_md}")
    return 0 if args.rebuild or record["figures"]["verdict"] == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
