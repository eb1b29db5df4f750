"""docs/scaling.md's plan is what benchmarks/reports/capacity_plan.py computes from the committed files."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from benchmarks.reports import capacity_plan  # noqa: E402


def test_the_scaling_doc_holds_the_plan_of_the_committed_measurements():
    figures = capacity_plan.plan(ROOT / "results/benchmarks")
    doc = (ROOT / "docs/scaling.md").read_text()
    assert capacity_plan.with_plan(doc, capacity_plan.markdown(figures)) == doc, (
        "docs/scaling.md is out of date with results/benchmarks: run python -m benchmarks.reports.capacity_plan --write")
    # the plan follows from its inputs: more actors never need fewer detectors or routers
    needs = [figures["needs"][n] for n in capacity_plan.ACTOR_COUNTS]
    assert all(a["detectors_224"] <= b["detectors_224"] and a["routers_224"] <= b["routers_224"]
               for a, b in zip(needs, needs[1:]))
