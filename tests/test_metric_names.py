"""The live view reads only figures the roles emit (it once read ``mean_batch`` and ``errors``
while the detector wrote ``batch_mean`` and ``errors_<kind>``, so its row always showed 0)."""

from __future__ import annotations

from deploy.live_view import _key_figures
from detector_service.service import ServiceStats


class ReadRecorder(dict):
    """The figures a role emitted, recording every name the reader asks for."""

    def __init__(self, figures: dict[str, float]) -> None:
        super().__init__(figures)
        self.asked: set[str] = set()

    def get(self, key, default=None):
        self.asked.add(key)
        return super().get(key, default)

    def __getitem__(self, key):
        self.asked.add(key)
        return super().__getitem__(key)

    def items(self):
        return super().items()


def read_by_live_view(role: str, figures: dict[str, float]) -> tuple[str, set[str]]:
    recorder = ReadRecorder(figures)
    row = _key_figures(role, recorder)
    return row, recorder.asked


def test_the_live_views_detector_row_reads_what_the_service_emits():
    stats = ServiceStats()
    stats.batch(3, [10.0, 12.0, 14.0])
    stats.batch(5, [20.0] * 5)
    stats.error("deadline")
    stats.error("overloaded")
    emitted = stats.snapshot(queue_depth=2)
    row, asked = read_by_live_view("detector", emitted)
    assert asked <= set(emitted), f"the live view reads {sorted(asked - set(emitted))}, which nobody emits"
    assert "batch 4.0" in row and "errors 2" in row and "queue 2" in row, row


def test_the_live_views_inference_row_reads_what_the_service_emits():
    from deploy.live_view import RATE
    from inference_service.service import InferenceStats

    stats = InferenceStats()
    stats.forward(requests=2, observations=8, forward_ms=12.0, latencies_ms=[20.0, 30.0])
    stats.forward(requests=4, observations=16, forward_ms=14.0, latencies_ms=[25.0] * 4)
    stats.error("bad_request")
    emitted = stats.snapshot(version=7)
    row, asked = read_by_live_view("inference", emitted)
    asked.add(RATE["inference"])
    assert asked <= set(emitted), f"the live view reads {sorted(asked - set(emitted))}, which nobody emits"
    assert "v7" in row and "actors a forward 3.0" in row and "obs 12.0" in row and "errors 1" in row, row
