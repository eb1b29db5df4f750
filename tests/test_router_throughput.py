"""benchmarks/parts/router_throughput.py: through a real router (client sessions only), every
message a publisher puts reaches the subscriber and is counted (counts, not rates: no
clock is raced), the JSON carries the figures and their provenance, and the payloads are
the real messages' encodings."""

from __future__ import annotations

import json

import pytest

from benchmarks.parts import router_throughput
from benchmarks.record import write_json
from protocol.messages import MaskRequest, TrajectoryChunk

pytestmark = pytest.mark.timeout(120)


def test_every_message_published_through_the_router_is_delivered_and_counted(tmp_path):
    payloads = {"small": b"s" * 5_000, "large": b"L" * 400_000}
    figures = router_throughput.measure(payloads, counts=[1, 2], window_s=1.0, warmup_s=0.3, drain_s=20.0,
                                        say=lambda _: None)
    cases = figures["cases"]
    assert [(c["payload"], c["publishers"]) for c in cases] == [("small", 1), ("small", 2), ("large", 1),
                                                                 ("large", 2)]
    for case in cases:
        assert case["published_total"] > 0 and case["lost"] == 0
        assert case["delivered_total"] == case["published_total"], case
        assert case["payload_bytes"] == len(payloads[case["payload"]])
        for name in ("delivered_mb_per_s", "delivered_msgs_per_s", "published_msgs_per_s", "router_cpu_cores"):
            assert name in case, name
    assert "small_p2_delivered_mb_per_s" in figures and "lost" in router_throughput.table(figures)

    path = tmp_path / "router.json"
    write_json(path, "router_throughput", figures)
    record = json.loads(path.read_text())
    assert record["benchmark"] == "router_throughput"
    assert {"date", "commit", "command", "machine", "load_average"} <= set(record["provenance"])
    assert len(record["figures"]["cases"]) == 4


def test_payloads_are_real_encoded_messages_of_the_sizes_expected():
    payloads = router_throughput.make_payloads(["chunk_224", "frame_raw", "frame_jpeg"], frame_source="synthetic")
    chunk = TrajectoryChunk.decode(payloads["chunk_224"])
    assert chunk.steps == 64 and chunk.obs["rgb"].shape == (64, 3, 224, 224)
    assert chunk.obs["goal_mask"].shape == (64, 1, 224, 224)
    raw, jpeg = MaskRequest.decode(payloads["frame_raw"]), MaskRequest.decode(payloads["frame_jpeg"])
    assert raw.frame.shape == jpeg.frame.shape == (800, 800, 3)
    assert len(payloads["frame_raw"]) > 800 * 800 * 3 > 5 * len(payloads["frame_jpeg"])
