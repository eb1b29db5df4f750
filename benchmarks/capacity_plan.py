"""The capacity plan of docs/scaling.md, computed from the committed capacity measurements.

Reads, from ``results/benchmarks/``:

- ``learner_intake_48.json`` (``benchmarks/learner_intake.py``): the env steps/s one learner
  takes in and trains on, 48 px, as offered load grows;
- ``detector_service.json`` (``benchmarks/detector_service.py``): one detector service's
  requests/s as clients grow, for its cost model (a fixed cost per call plus a cost per image);
- ``router_throughput.json`` (``benchmarks/router_throughput.py``): one Zenoh router's
  delivered MB/s for 224 px chunks and 800 px frames, raw and JPEG;
- ``system_throughput.json`` and ``env_speed.json``: env steps/s of one actor.

Prints the plan as markdown (how many actors one learner, one detector and one router
feed; what 8, 64 and 512 actors need) and draws ``docs/images/scaling.png``. Every figure
comes from a file; the arithmetic is in :func:`plan` and says what it assumes.

    python benchmarks/capacity_plan.py [--results results/benchmarks] [--plot docs/images/scaling.png]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
ACTOR_COUNTS = (8, 64, 512)
CHUNK_STEPS_224 = 64  # the steps in router_throughput's chunk_224 payload


def load(results: Path, name: str) -> dict[str, Any]:
    path = results / f"{name}.json"
    if not path.exists():
        raise SystemExit(f"missing {path}: run benchmarks/{name.split('_48')[0]}.py --json {path} first")
    return json.loads(path.read_text())


def best(cases: list[dict[str, Any]], payload: str, key: str) -> float:
    return max(c[key] for c in cases if c["payload"] == payload)


def plan(results: Path) -> dict[str, Any]:
    """Measured limits and the counts they imply.

    Assumes an actor with one env asks for one mask per step (the detector's worst case;
    ``latest`` asks less) and sends every step's observation once in a chunk; each limit
    is of one process on this 2-core machine, so a bigger box moves every limit.
    """
    intake = load(results, "learner_intake_48")["figures"]
    detector = load(results, "detector_service")["figures"]
    router = load(results, "router_throughput")["figures"]["cases"]
    system = load(results, "system_throughput")["figures"]
    env = load(results, "env_speed")["figures"]

    actor_48 = system["collect_only_steps_per_s_1"]  # one actor, small image (its config's), collect-only
    actor_224 = env["camera224_gtmask_env_steps_per_cpu_s"]  # one env process with a core to itself
    learner_48 = intake["intake_limit_steps_per_s"]
    trained_48 = max(r["trained_steps_per_s"] for r in intake["rates"])
    clients = sorted(int(k.split("_")[1]) for k in detector if k.startswith("gathered_") and k.endswith("_clients_rps"))
    detector_rps = max(detector[f"gathered_{n}_clients_rps"] for n in clients)
    chunk_mb_per_step_224 = next(c["payload_bytes"] for c in router if c["payload"] == "chunk_224") / CHUNK_STEPS_224 / 1e6
    frame_mb = {p: next(c["payload_bytes"] for c in router if c["payload"] == p) / 1e6
                for p in ("frame_raw", "frame_jpeg")}
    router_mb = {p: best(router, p, "delivered_mb_per_s") for p in ("chunk_224", "frame_raw", "frame_jpeg")}
    # An actor at 224 px through a router: its chunks plus one JPEG frame per step.
    actor_mb_224 = actor_224 * (chunk_mb_per_step_224 + frame_mb["frame_jpeg"])
    per = {
        "actors_per_learner_48": learner_48 / actor_48,
        "actors_per_detector_one_mask_a_step_48": detector_rps / actor_48,
        "actors_per_detector_one_mask_a_step_224": detector_rps / actor_224,
        "actors_per_router_224": min(router_mb["chunk_224"], router_mb["frame_jpeg"]) / actor_mb_224,
    }
    needs = {n: {"learner_steps_per_s_48": n * actor_48,
                 "detectors_48": math.ceil(n / per["actors_per_detector_one_mask_a_step_48"]),
                 "detectors_224": math.ceil(n / per["actors_per_detector_one_mask_a_step_224"]),
                 "routers_224": math.ceil(n / per["actors_per_router_224"]),
                 "network_mb_per_s_224": n * actor_mb_224} for n in ACTOR_COUNTS}
    return {"measured": {"actor_steps_per_s_48": actor_48, "actor_steps_per_s_224": actor_224,
                         "learner_intake_steps_per_s_48": learner_48, "learner_trained_steps_per_s_48": trained_48,
                         "detector_requests_per_s": detector_rps, "detector_full_batch_cost_ms":
                         detector["full_batch_cost_ms"], "detector_max_batch": detector["max_batch"],
                         "router_mb_per_s": router_mb, "chunk_mb_per_step_224": chunk_mb_per_step_224,
                         "frame_mb": frame_mb, "actor_mb_per_s_224": actor_mb_224},
            "per_process": per, "needs": needs}


def markdown(p: dict[str, Any]) -> str:
    m, per = p["measured"], p["per_process"]
    lines = ["| limit of one process (measured) | value | feeds |", "|---|---|---|",
             f"| learner, 48 px: env steps/s taken in (trained) | {m['learner_intake_steps_per_s_48']:.0f} "
             f"({m['learner_trained_steps_per_s_48']:.0f}) | {per['actors_per_learner_48']:.1f} actors of "
             f"{m['actor_steps_per_s_48']:.0f} steps/s |",
             f"| detector, {m['detector_full_batch_cost_ms']:.0f} ms a batch of {m['detector_max_batch']:.0f}: "
             f"requests/s | {m['detector_requests_per_s']:.0f} | {per['actors_per_detector_one_mask_a_step_48']:.1f} "
             f"actors at 48 px, {per['actors_per_detector_one_mask_a_step_224']:.1f} at 224 px (one mask a step) |",
             f"| router: MB/s of 224 px chunks / raw frames / JPEG frames | "
             f"{m['router_mb_per_s']['chunk_224']:.0f} / {m['router_mb_per_s']['frame_raw']:.0f} / "
             f"{m['router_mb_per_s']['frame_jpeg']:.0f} | {per['actors_per_router_224']:.1f} actors at 224 px "
             f"({m['actor_mb_per_s_224']:.1f} MB/s each: chunks + a JPEG frame a step) |",
             "", "| actors | learner must take in (48 px) | detectors (48 / 224 px) | routers (224 px) | "
             "network (224 px) |", "|---|---|---|---|---|"]
    for n, need in p["needs"].items():
        lines.append(f"| {n} | {need['learner_steps_per_s_48']:.0f} steps/s "
                     f"({need['learner_steps_per_s_48'] / m['learner_intake_steps_per_s_48']:.1f}x one learner) | "
                     f"{need['detectors_48']} / {need['detectors_224']} | {need['routers_224']} | "
                     f"{need['network_mb_per_s_224']:.0f} MB/s |")
    return "\n".join(lines) + "\n"


def draw(results: Path, out: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    intake = load(results, "learner_intake_48")["figures"]["rates"]
    detector = load(results, "detector_service")["figures"]
    router = load(results, "router_throughput")["figures"]["cases"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    offered = [r["offered_steps_per_s"] for r in intake]
    axes[0].plot(offered, [r["accepted_steps_per_s"] for r in intake], "o-", label="taken in")
    axes[0].plot(offered, [r["trained_steps_per_s"] for r in intake], "s-", label="trained on")
    axes[0].plot(offered, offered, ":", color="grey", label="offered")
    axes[0].set(xscale="log", yscale="log", xlabel="offered env steps/s", ylabel="env steps/s",
                title="one learner, 48 px")
    clients = sorted(int(k.split("_")[1]) for k in detector if k.startswith("gathered_") and k.endswith("_clients_rps"))
    for mode in ("unbatched", "batched", "gathered"):
        axes[1].plot(clients, [detector[f"{mode}_{n}_clients_rps"] for n in clients], "o-", label=mode)
    axes[1].set(xscale="log", xlabel="clients", ylabel="requests/s", title="one detector service")
    for payload in ("chunk_224", "frame_raw", "frame_jpeg"):
        cases = [c for c in router if c["payload"] == payload]
        axes[2].plot([c["publishers"] for c in cases], [c["delivered_mb_per_s"] for c in cases], "o-", label=payload)
    axes[2].set(xlabel="publishers", ylabel="delivered MB/s", title="one Zenoh router")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", default=str(ROOT / "results/benchmarks"))
    parser.add_argument("--plot", default=str(ROOT / "docs/images/scaling.png"))
    parser.add_argument("--json", dest="json_path", help="also write the plan's figures here")
    args = parser.parse_args()
    results = Path(args.results)
    figures = plan(results)
    print(markdown(figures))
    draw(results, Path(args.plot))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
