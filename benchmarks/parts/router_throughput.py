"""One Zenoh router's throughput, as a multi-host run uses it: every process a client of it.

What it measures. A router started as ``gcrl router`` starts one (``deploy.router.main``:
a Python Zenoh session in mode "router", listening on a free loopback port), one
subscriber process and P publisher processes (P = ``--counts``, default 1, 2, 4), each a
client connected to the router only (``zenoh.mode = "client"``, the multi-host config's),
so every message crosses the router: publisher -> router -> subscriber. The publishers
put one payload as fast as congestion control BLOCK lets them (how actors send chunks),
each on its own key; the subscriber counts messages and bytes. Payloads
(``--payloads``):

- ``chunk_224``: an encoded TrajectoryChunk of 64 steps at 224 px with a goal mask (random
  observations: raw arrays, the size does not depend on them), about 12.9 MB;
- ``frame_raw`` / ``frame_jpeg``: an encoded MaskRequest carrying one 800x800 detector
  frame rendered by the simulator, raw (1.9 MB) and JPEG (OpenCV, quality 90, what
  ``detector.frame_encoding = "jpeg"`` sends). In a run frames travel as queries, not
  puts; the router forwards the bytes the same way.

For each payload and P: ``--warmup`` s, then a window of ``--window`` s in which the
delivered MB/s and messages/s at the subscriber, the publish rate the publishers achieved
(messages/s and MB/s, all together) and the router process's CPU (cores busy, from
/proc) are measured. Then the publishers stop and every message they published must
arrive (``lost`` counts the shortfall after ``--drain`` s; BLOCK should give none). A
router whose CPU is near one core while delivered MB/s stays flat as P grows is the
router's limit; on a machine with fewer cores than processes the publishers, router and
subscriber share them and the figure is the machine's.

For the capacity plan (docs/scaling.md), on a quiet machine with at least 8 cores::

    .venv/bin/python -m benchmarks.parts.router_throughput --counts 1,2,4 --warmup 3 --window 15 \\
        --json results/benchmarks/router_throughput.json

(``--frame synthetic`` instead of the rendered frame where MuJoCo cannot render; the
JPEG's size, and so its rate, then differ from a real frame's.)
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.record import (
    write_json,
)
from protocol.config import SystemConfig, ZenohConfig
from protocol.config_loading import from_dict, load_config, to_dict
from protocol.messages import MaskRequest
from protocol.session import free_port, open_session

PAYLOADS = ("chunk_224", "frame_raw", "frame_jpeg")


# --- payloads --------------------------------------------------------------------------------
def detector_frame(source: str = "render", size: int = 800) -> np.ndarray:
    """An 800x800 RGB frame: rendered by the simulator, or synthetic (smooth shading and a
    few flat boxes: compresses about as a rendered table scene does, not as noise)."""
    if source == "render":
        os.environ.setdefault("MUJOCO_GL", "egl")
        from actors.sim.env import ReachGraspEnv

        env = ReachGraspEnv(detector_size=size)
        env.reset(seed=3)
        frame = env.render_detector_frame()
        env.close()
        return frame
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / size
    frame = np.stack([120 + 60 * x, 110 + 50 * y, 100 + 40 * (x * y)], axis=-1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0, y0 = rng.integers(0, size - 120, 2)
        frame[y0:y0 + 100, x0:x0 + 100] = rng.integers(30, 230, 3)
    return np.clip(frame + rng.normal(0, 2, frame.shape), 0, 255).astype(np.uint8)


def make_payloads(names: list[str], frame_source: str = "render") -> dict[str, bytes]:
    payloads: dict[str, bytes] = {}
    if "chunk_224" in names:
        from benchmarks.parts.learner_intake import example_chunk

        config = load_config(SystemConfig, overrides=["env.image_size=224", "env.goal_mode='mask'",
                                                      "actors.chunk_steps=64"])
        payloads["chunk_224"] = example_chunk(config, np.random.default_rng(0)).encode()
    if {"frame_raw", "frame_jpeg"} & set(names):
        frame = detector_frame(frame_source)
        request = MaskRequest(run_id="bench", actor_id=0, env_id=0, request_id=1, prompt="apple", frame=frame,
                              policy_size=224, gt_boxes=np.zeros((0, 4), np.float32), gt_labels=[])
        for name, encoding in (("frame_raw", "raw"), ("frame_jpeg", "jpeg")):
            if name in names:
                payloads[name] = request.encode(encoding)
    return {name: payloads[name] for name in names}


# --- the processes ---------------------------------------------------------------------------
def router_main(config_data: dict, listen: str, parent_pid: int) -> None:
    from deploy.processes import die_with_parent
    from deploy.router import main

    die_with_parent(parent_pid)
    sys.stdout = open(os.devnull, "w")  # its "N sessions connected" lines
    main(from_dict(SystemConfig, config_data), listen=[listen], report_every_s=3600.0)


def _client(endpoint: str) -> Any:
    return open_session(ZenohConfig(mode="client", connect=[endpoint]))


def subscriber_main(endpoint: str, prefix: str, totals: Any, commands: Any, reports: Any, parent_pid: int) -> None:
    """Counts every message under ``prefix``: in total (shared, for the windows) and per key
    (messages, bytes, highest sequence number: for the losses)."""
    from deploy.processes import die_with_parent

    die_with_parent(parent_pid)
    session = _client(endpoint)
    lock = threading.Lock()
    per_key: dict[str, list[int]] = {}

    def on_sample(sample: Any) -> None:
        size = len(sample.payload)
        seq = int.from_bytes(sample.attachment.to_bytes(), "little") if sample.attachment is not None else -1
        key = str(sample.key_expr)
        with lock:
            entry = per_key.setdefault(key, [0, 0, -1])
            entry[0] += 1
            entry[1] += size
            entry[2] = max(entry[2], seq)
        with totals.get_lock():
            totals[0] += 1
            totals[1] += size

    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    reports.put(("ready", None))
    try:
        while True:
            command = commands.get()
            if command == "stop":
                break
            with lock:
                reports.put(("counts", {k: list(v) for k, v in per_key.items()}))
    finally:
        sub.undeclare()
        session.close()


def publisher_main(index: int, endpoint: str, payloads: dict[str, bytes], phase: Any, published: Any,
                   commands: Any, reports: Any, parent_pid: int) -> None:
    """Waits for ("run", case, payload name, key): declares a publisher there, says ready
    once the subscriber matches it, then puts while ``phase`` holds that case's number."""
    import zenoh

    from deploy.processes import die_with_parent

    die_with_parent(parent_pid)
    session = _client(endpoint)
    try:
        while True:
            command = commands.get()
            if command[0] == "stop":
                break
            _, case, name, key = command
            publisher = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 30
            while not publisher.matching_status and time.monotonic() < deadline:
                time.sleep(0.01)
            reports.put(("ready", index, bool(publisher.matching_status)))
            while phase.value != case:
                time.sleep(0.001)
            payload, seq = payloads[name], 0
            while phase.value == case:
                publisher.put(payload, attachment=seq.to_bytes(8, "little"))
                seq += 1
                published[index] = seq
            publisher.undeclare()
            reports.put(("done", index, seq))
    finally:
        session.close()


def cpu_seconds(pid: int) -> float:
    """utime + stime of a live process (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --- the measurement -------------------------------------------------------------------------
def _get(q: Any, kind: str, timeout_s: float) -> tuple:
    item = q.get(timeout=timeout_s)
    if item[0] != kind:
        raise RuntimeError(f"expected {kind!r}, got {item!r}")
    return item


def measure(payloads: dict[str, bytes], counts: list[int], window_s: float, warmup_s: float,
            drain_s: float = 30.0, say: Any = print) -> dict[str, Any]:
    spawn = mp.get_context("spawn")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    prefix = f"routerbench{uuid.uuid4().hex[:8]}"
    config = load_config(SystemConfig, overrides=[f"run.id='{prefix}'", "run.log_level='WARNING'"])
    router = spawn.Process(target=router_main, args=(to_dict(config), endpoint, os.getpid()), name="router")
    totals = spawn.Array("q", 2)  # messages, bytes delivered
    sub_commands, sub_reports = spawn.Queue(), spawn.Queue()
    n = max(counts)
    phase = spawn.Value("i", 0)
    published = spawn.Array("q", n)
    pub_commands = [spawn.Queue() for _ in range(n)]
    pub_reports = spawn.Queue()
    procs: list[Any] = []
    cases: list[dict[str, Any]] = []
    try:
        router.start()
        time.sleep(1.0)
        subscriber = spawn.Process(target=subscriber_main, name="subscriber",
                                   args=(endpoint, prefix, totals, sub_commands, sub_reports, os.getpid()))
        procs = [subscriber] + [
            spawn.Process(target=publisher_main, name=f"publisher{i}",
                          args=(i, endpoint, payloads, phase, published, pub_commands[i], pub_reports, os.getpid()))
            for i in range(n)]
        for p in procs:
            p.start()
        _get(sub_reports, "ready", 120)
        case = 0
        for name, payload in payloads.items():
            for count in counts:
                case += 1
                key_of = {i: f"{prefix}/{name}/p{count}/{i}" for i in range(count)}
                for i in range(count):
                    published[i] = 0
                    pub_commands[i].put(("run", case, name, key_of[i]))
                matched = [_get(pub_reports, "ready", 120)[2] for _ in range(count)]
                if not all(matched):
                    raise RuntimeError(f"{name} x {count}: a publisher never matched the subscriber")
                phase.value = case
                time.sleep(warmup_s)
                t0, d0, b0 = time.monotonic(), totals[0], totals[1]
                p0, r0 = sum(published[i] for i in range(count)), cpu_seconds(router.pid)
                time.sleep(window_s)
                t1, d1, b1 = time.monotonic(), totals[0], totals[1]
                p1, r1 = sum(published[i] for i in range(count)), cpu_seconds(router.pid)
                phase.value = -case
                final = {}
                for _ in range(count):
                    _, i, sent = _get(pub_reports, "done", 120)
                    final[key_of[i]] = sent
                deadline = time.monotonic() + drain_s
                while True:  # until every message published has arrived, or the drain time is up
                    sub_commands.put("report")
                    delivered = _get(sub_reports, "counts", 60)[1]
                    got = {k: delivered.get(k, [0, 0, -1])[0] for k in final}
                    if all(got[k] >= final[k] for k in final) or time.monotonic() > deadline:
                        break
                    time.sleep(0.2)
                dt = t1 - t0
                row = {
                    "payload": name, "publishers": count, "payload_bytes": len(payload),
                    "delivered_msgs_per_s": (d1 - d0) / dt, "delivered_mb_per_s": (b1 - b0) / dt / 1e6,
                    "published_msgs_per_s": (p1 - p0) / dt,
                    "published_mb_per_s": (p1 - p0) * len(payload) / dt / 1e6,
                    "router_cpu_cores": (r1 - r0) / dt,
                    "published_total": float(sum(final.values())), "delivered_total": float(sum(got.values())),
                    "lost": float(sum(max(0, final[k] - got[k]) for k in final)), "window_s": dt,
                }
                cases.append(row)
                say(f"  {name} x {count}: {row['delivered_mb_per_s']:.0f} MB/s delivered")
    finally:
        phase.value = -1
        for q in pub_commands:
            q.put(("stop",))
        sub_commands.put("stop")
        for p in procs:
            p.join(30)
            if p.is_alive():
                p.terminate()
                p.join(5)
        if router.is_alive():
            router.terminate()  # SIGTERM: the role harness closes the session
            router.join(30)
        if router.is_alive():
            router.kill()
            router.join(5)
    figures: dict[str, Any] = {"cases": cases, "settings": {"counts": counts, "window_s": window_s,
                                                             "warmup_s": warmup_s, "transport": "tcp loopback",
                                                             "congestion_control": "block"}}
    for row in cases:  # flat figures too, for tables that read one number
        stem = f"{row['payload']}_p{row['publishers']}"
        figures[f"{stem}_delivered_mb_per_s"] = row["delivered_mb_per_s"]
        figures[f"{stem}_delivered_msgs_per_s"] = row["delivered_msgs_per_s"]
    return figures


def table(figures: dict[str, Any]) -> str:
    lines = [f"{'payload':<11} {'bytes':>10} {'pubs':>4} {'deliv MB/s':>10} {'deliv msg/s':>11} "
             f"{'pub msg/s':>10} {'pub MB/s':>9} {'router cpu':>10} {'lost':>5}"]
    for r in figures["cases"]:
        lines.append(f"{r['payload']:<11} {r['payload_bytes']:>10} {r['publishers']:>4} "
                     f"{r['delivered_mb_per_s']:>10.1f} {r['delivered_msgs_per_s']:>11.1f} "
                     f"{r['published_msgs_per_s']:>10.1f} {r['published_mb_per_s']:>9.1f} "
                     f"{r['router_cpu_cores']:>10.2f} {r['lost']:>5.0f}")
    lines.append(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--payloads", default=",".join(PAYLOADS), help=f"comma-separated, of {', '.join(PAYLOADS)}")
    parser.add_argument("--counts", default="1,2,4", help="publisher counts")
    parser.add_argument("--window", type=float, default=10.0, help="seconds measured per case")
    parser.add_argument("--warmup", type=float, default=2.0, help="seconds of publishing before each window")
    parser.add_argument("--drain", type=float, default=30.0, help="seconds to wait for the last messages")
    parser.add_argument("--frame", choices=("render", "synthetic"), default="render",
                        help="the detector frame: rendered by the simulator (MuJoCo) or synthetic")
    parser.add_argument("--json", dest="json_path", help="write the figures (with provenance) here")
    args = parser.parse_args(argv)
    names = [p for p in args.payloads.split(",") if p]
    unknown = set(names) - set(PAYLOADS)
    if unknown:
        parser.error(f"unknown payloads {sorted(unknown)}; choose from {', '.join(PAYLOADS)}")
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    payloads = make_payloads(names, args.frame)
    figures = measure(payloads, [int(c) for c in args.counts.split(",")], args.window, args.warmup, args.drain)
    figures["settings"]["frame_source"] = args.frame
    print(table(figures))
    if args.json_path:
        write_json(args.json_path, "router_throughput", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
