"""The cores' idle time while episodes start, side by side: ``actors.first_frame`` 'wait' against 'empty'.

The collect-only system (``system_throughput.py``'s item-1 system, ``learner.epochs=0``) at 2
actors of 4 envs, in rounds that alternate the two settings. Printed per run: steps/s, the
share of the machine's core time that was idle and stolen (/proc/stat), and every process's
CPU per env step. With 'wait' an env's first step waits for its mask, with 'empty' it acts on
an empty mask: the idle time between them is what waiting for first masks costs the cores.

    python -m benchmarks.system.first_frame_idle [--rounds 2] [--seconds 20] [--json PATH]
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.record import write_json
from benchmarks.system.system_throughput import system_overrides, system_rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--envs-per-actor", type=int, default=4)
    parser.add_argument("--json", dest="json_path")
    args = parser.parse_args()
    base = system_overrides(2, args.envs_per_actor) + ["learner.epochs=0"]
    fig: dict[str, float] = {"rounds": args.rounds, "envs_per_actor": args.envs_per_actor, "actors": 2}
    runs: dict[str, list[dict[str, float]]] = {"wait": [], "empty": []}
    print(f"{'round':>5} {'first_frame':>11} {'steps/s':>8} {'idle':>6} {'stolen':>7}  CPU us per env step")
    for r in range(args.rounds):
        for setting in runs:
            machine: dict[str, float] = {}
            roles: dict[str, float] = {}
            rate = system_rate(base + [f"actors.first_frame='{setting}'"], args.seconds, machine=machine,
                               role_cpu_us_per_step=roles)
            got = {"steps_per_s": rate, **machine, **{f"cpu_us_per_step_{k}": v for k, v in roles.items()}}
            runs[setting].append(got)
            fig.update({f"{setting}_{k}_round{r}": v for k, v in got.items()})
            print(f"{r:>5} {setting:>11} {rate:8.1f} {machine['idle_fraction']:6.1%} {machine['steal_fraction']:7.1%}  "
                  + ", ".join(f"{k} {v:.0f}" for k, v in sorted(roles.items())))
    for setting, got in runs.items():
        for key in ("steps_per_s", "idle_fraction", "steal_fraction"):
            fig[f"{setting}_{key}"] = float(np.median([g[key] for g in got]))
        print(f"median {setting}: {fig[f'{setting}_steps_per_s']:.1f} steps/s, "
              f"{fig[f'{setting}_idle_fraction']:.1%} idle")
    if args.json_path:
        write_json(args.json_path, "first_frame_idle", fig)


if __name__ == "__main__":
    main()
