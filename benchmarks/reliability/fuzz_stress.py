"""Bad input at full speed against a running system, from a separate process.

It joins the run's Zenoh network and, for ``--seconds``, sends random and mutated
payloads as fast as Zenoh takes them to every key a role listens on: mask requests to
the detector's queryable, garbage on the trajectory, weights, ack, control, stats and
episodes keys, and queries to the learner's latest-weights queryable. Each payload is
first decoded here with the key's own message class, so the tool knows which ones are
malformed; the receivers must reject every one of those with a counted, named error:

    detector/mask    MaskReply(ok=False, error_kind='bad_request'); detector total_errors_bad_request
    trajectory       learner chunks_rejected/<reason>
    weights, ack     each actor's bad_messages/weights, bad_messages/ack
    control          bad_messages/control of every role (and nothing stops)
    stats            the launcher's monitor (printed at the end of the run) and this tool's
    episodes         no role listens while training (``gcrl eval`` and benchmarks/reliability/faults.py do)

Mask requests also get decodable mutants (flipped pixels, odd fields), which must be
answered, OK or with a named error. Meanwhile the system's own traffic must keep flowing:
the learner keeps updating and the detector keeps serving actors. It prints what was
sent, what each receiver counted, and whether each expectation held.

    python -m benchmarks.reliability.fuzz_stress --connect tcp/127.0.0.1:7447 --run-id local --seconds 20
"""

from __future__ import annotations

import argparse
import struct
import sys
import threading
import time
from collections import Counter
from typing import Any

import numpy as np

from benchmarks.record import write_json
from protocol import keys
from protocol.messages import (
    ChunkAck,
    Control,
    EpisodeReport,
    MaskReply,
    MaskRequest,
    PolicyWeights,
    Stats,
    TrajectoryChunk,
)
from protocol.metric_names import Role as R
from protocol.stats_watch import StatsWatch
from testkit.chunks import episode_summary, make_chunk


def templates(run_id: str) -> dict[str, tuple[type, bytes]]:
    """A valid message of each kind a key carries: the seeds of the mutations."""
    steps = 4
    summary = episode_summary(episode=1, seed=3, objects=["apple", "block"], n_objects=2, episode_return=1.5,
                              touched=True, policy_version_last=1)
    chunk = make_chunk(steps, 4, {"proprio": (10,)}, run_id=run_id, chunk_index=7, log_probs=np.zeros(steps, np.float32),
                       episodes=[summary])
    frame = np.random.default_rng(0).integers(0, 255, (36, 36, 3), dtype=np.uint8)
    request = MaskRequest(run_id=run_id, actor_id=0, env_id=0, request_id=1, prompt="apple", frame=frame,
                          policy_size=36, n_objects=1, gt_boxes=np.array([[2, 2, 20, 20]], np.float32),
                          gt_labels=["apple"])
    return {
        "detector/mask": (MaskRequest, request.encode("raw")),
        "trajectory": (TrajectoryChunk, chunk.encode()),
        "weights": (PolicyWeights, PolicyWeights(run_id=run_id, version=1, state=b"\0" * 64).encode()),
        "ack": (ChunkAck, ChunkAck(actor_id=0, chunks_received=3, policy_version=1).encode()),
        "control": (Control, Control(command="no-such-command-for-fuzzing", reason="fuzz").encode()),
        "stats": (Stats, Stats(role="actor", name="actor0", pid=1, unix_time=0.0, status="x",
                               figures={"steps": 1.0}).encode()),
        "episodes": (EpisodeReport, EpisodeReport(run_id=run_id, summary=summary).encode()),
    }


def mutate(rng: np.random.Generator, valid: bytes, others: list[bytes]) -> bytes:
    """One random corruption of ``valid``: garbage, truncation, flipped header bytes, a lie
    about the header length, another message's bytes, or flips anywhere."""
    data = bytearray(valid)
    kind = int(rng.integers(7))
    if kind == 0:
        return rng.integers(0, 256, int(rng.integers(0, 2048)), dtype=np.uint8).tobytes()
    if kind == 1:
        return bytes(data[: int(rng.integers(0, len(data)))])
    if kind == 2:
        for _ in range(int(rng.integers(1, 9))):
            data[int(rng.integers(0, min(len(data), 96)))] = int(rng.integers(256))
        return bytes(data)
    if kind == 3 and len(data) >= 13:
        data[9:13] = struct.pack("<I", int(rng.integers(0, 2**32)))
        return bytes(data)
    if kind == 4:
        return others[int(rng.integers(len(others)))]
    if kind == 5:
        return bytes(data[:13]) + rng.integers(0, 256, int(rng.integers(0, 512)), dtype=np.uint8).tobytes()
    for _ in range(int(rng.integers(1, 17))):
        data[int(rng.integers(0, len(data)))] = int(rng.integers(256))
    return bytes(data)


def decodes(cls: type, payload: bytes) -> str:
    """'valid', 'malformed' (ProtocolError, as promised) or 'decoder_crash' (any other error)."""
    try:
        cls.decode(payload)
        return "valid"
    except ValueError:
        return "malformed"
    except Exception:  # a decoder bug: the tool reports it
        return "decoder_crash"


def malformed_payload(rng: np.random.Generator, cls: type, valid: bytes, others: list[bytes]) -> bytes:
    for _ in range(20):
        payload = mutate(rng, valid, others)
        if decodes(cls, payload) == "malformed":
            return payload
    return b""  # always malformed: no magic


def actor_ids(session: Any, run_id: str, settle_s: float = 1.5, give_up_s: float = 10.0) -> list[int]:
    """The actors alive now: asked until no new one has answered for ``settle_s`` (a fresh
    session reaches the peers gossip tells it of one by one, so a single ask may see only some)."""
    ids: set[int] = set()
    started = last_new = time.monotonic()
    while time.monotonic() - last_new < settle_s and time.monotonic() - started < give_up_s:
        for reply in session.liveliness().get(keys.liveliness(run_id, "actor", "*"), timeout=1.0):
            if reply.ok is not None:
                _, name = keys.parse_liveliness(str(reply.ok.key_expr))
                if name.startswith("actor") and name[5:].isdigit() and int(name[5:]) not in ids:
                    ids.add(int(name[5:]))
                    last_new = time.monotonic()
        time.sleep(0.1)
    return sorted(ids)


def receiver_counts(w: StatsWatch, actors: list[int]) -> dict[str, float]:
    """Every counter of rejected input the roles publish, by receiver and kind."""
    learner = w.figures("learner", "learner")
    counts = {
        "detector_bad_request": w.figure("detector", "detector", "total_errors_bad_request"),
        "detector_bad_control": w.figure("detector", "detector", R.bad_messages("control")),
        "detector_served": w.figure("detector", "detector", "total_served"),
        "learner_chunks_rejected": sum(v for k, v in learner.items() if k.startswith("chunks_rejected/")),
        "learner_bad_control": w.figure("learner", "learner", R.bad_messages("control")),
        "learner_version": w.figure("learner", "learner", "version"),
        "learner_chunks_received": w.figure("learner", "learner", "chunks_received"),
    }
    for a in actors:
        for kind in ("weights", "ack", "control"):
            counts[f"actor{a}_bad_{kind}"] = w.figure("actor", f"actor{a}", R.bad_messages(kind))
    return counts


def fuzz(session: Any, run_id: str, seconds: float, seed: int = 0, query_threads: int = 4,
         settle_s: float = 20.0) -> dict[str, Any]:
    """Send bad input for ``seconds``; return what was sent, counted and expected (flat)."""
    import zenoh

    rng = np.random.default_rng(seed)
    tmpl = templates(run_id)
    all_valid = [payload for _, payload in tmpl.values()]
    watcher = StatsWatch(session, run_id)
    actors = actor_ids(session, run_id)
    time.sleep(3.0)  # a first Stats from every role
    before = receiver_counts(watcher, actors)

    pub_keys = {"trajectory": keys.trajectories(run_id, 0), "weights": keys.weights(run_id),
                "control": keys.control(run_id), "stats": keys.stats(run_id, "fuzz", "fuzz"),
                "episodes": keys.episodes(run_id, 0)}
    pub_keys.update({f"ack/{a}": keys.chunk_acks(run_id, a) for a in actors})
    publishers = {name: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                  for name, key in pub_keys.items()}
    sent: Counter[str] = Counter()
    replies: Counter[str] = Counter()
    lock = threading.Lock()
    stop_at = time.monotonic() + seconds

    # Queries wait up to 15 s: on a loaded machine a flood can hold answers back for seconds,
    # and a late answer is still an answer (every malformed request must get 'bad_request').
    def query_loop(thread_seed: int) -> None:
        qrng = np.random.default_rng(thread_seed)
        cls, valid = tmpl["detector/mask"]
        while time.monotonic() < stop_at:
            if qrng.random() < 0.1:  # the learner's queryable ignores payloads: it must still answer
                got = sum(r.ok is not None for r in session.get(keys.latest_weights(run_id),
                                                               payload=mutate(qrng, valid, all_valid), timeout=15.0))
                with lock:
                    sent["latest_weights_queries"] += 1
                    replies["latest_weights_answered"] += int(got > 0)
                continue
            payload = mutate(qrng, valid, all_valid)
            verdict = decodes(cls, payload)
            outcome = "no_reply"
            for reply in session.get(keys.mask_requests(run_id), payload=payload, timeout=15.0):
                if reply.ok is None:
                    outcome = "error_reply"
                    continue
                try:
                    answer = MaskReply.decode(reply.ok.payload.to_bytes())
                    outcome = "ok" if answer.ok else answer.error_kind
                except ValueError:
                    outcome = "bad_reply"
            with lock:
                sent[f"mask_{verdict}"] += 1
                replies[f"mask_{verdict}->{outcome}"] += 1

    threads = [threading.Thread(target=query_loop, args=(seed * 100 + i,), daemon=True) for i in range(query_threads)]
    for t in threads:
        t.start()
    started = time.monotonic()
    names = list(publishers)
    while time.monotonic() < stop_at:
        name = names[int(rng.integers(len(names)))]
        cls, valid = tmpl[name.split("/")[0]]
        payload = malformed_payload(rng, cls, valid, all_valid)
        publishers[name].put(payload)
        with lock:
            sent[name] += 1
    elapsed = time.monotonic() - started
    for t in threads:
        t.join(10.0)

    expected = {
        "detector_bad_request": sent["mask_malformed"],
        "detector_bad_control": sent["control"],
        "learner_chunks_rejected": sent["trajectory"],
        "learner_bad_control": sent["control"],
        **{f"actor{a}_bad_weights": sent["weights"] for a in actors},
        **{f"actor{a}_bad_ack": sent[f"ack/{a}"] for a in actors},
        **{f"actor{a}_bad_control": sent["control"] for a in actors},
    }

    def deltas() -> dict[str, float]:
        now = receiver_counts(watcher, actors)
        return {k: now[k] - before.get(k, 0.0) for k in now}

    end = time.monotonic() + settle_s  # counters arrive with each role's next Stats
    while time.monotonic() < end and any(deltas()[k] < v for k, v in expected.items()):
        time.sleep(0.5)
    got = deltas()
    for publisher in publishers.values():
        publisher.undeclare()
    watcher.close()

    report: dict[str, Any] = {"seconds": round(elapsed, 1), "actors": len(actors)}
    report.update({f"sent_{k.replace('/', '_')}": int(v) for k, v in sent.items()})
    report["sent_total"] = int(sum(sent.values()))
    report["sent_per_s"] = round(report["sent_total"] / max(elapsed, 1e-9), 1)
    report.update({f"reply_{k.replace('->', '_to_')}": int(v) for k, v in replies.items()})
    report.update({f"counted_{k}": int(v) for k, v in got.items()})
    report.update({f"expected_{k}": int(v) for k, v in expected.items()})
    report["fuzzer_saw_bad_stats"] = watcher.undecodable
    mask_malformed_named = replies["mask_malformed->bad_request"]
    report["all_malformed_counted"] = all(got[k] == v for k, v in expected.items())
    report["malformed_mask_requests_refused_by_name"] = mask_malformed_named == sent["mask_malformed"]
    report["decoder_crashes"] = int(sent["mask_decoder_crash"])
    report["detector_kept_serving"] = got["detector_served"] > 0
    report["learner_kept_updating"] = got["learner_version"] > 0
    report["latest_weights_always_answered"] = (replies["latest_weights_answered"]
                                                == sent["latest_weights_queries"])
    return report


def main(argv: list[str] | None = None) -> int:
    from protocol.config import ZenohConfig
    from protocol.session import open_session

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="Zenoh endpoint of the run, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--run-id", required=True)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write the report as one flat JSON object")
    args = parser.parse_args(argv)
    session = open_session(ZenohConfig(mode="peer", connect=[args.connect], listen=[]))
    try:
        report = fuzz(session, args.run_id, args.seconds, args.seed)
    finally:
        session.close()
    width = max(len(k) for k in report)
    for key, value in report.items():
        print(f"{key:<{width}}  {value}")
    if args.json:
        write_json(args.json, "fuzz_stress", report)
    checks = ("all_malformed_counted", "malformed_mask_requests_refused_by_name", "detector_kept_serving",
              "learner_kept_updating", "latest_weights_always_answered")
    return 0 if all(report[c] for c in checks) and not report["decoder_crashes"] else 1


if __name__ == "__main__":
    sys.exit(main())
