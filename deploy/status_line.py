"""The one line that says how a run goes: the live view's title and the launcher's status line.

Both read the roles' latest Stats figures through :func:`run_status`, by the names in
``protocol/metric_names.py``, so what the table shows and what ``--no-live`` prints agree.
"""

from __future__ import annotations

from collections.abc import Mapping

from protocol.metric_names import Actor as A
from protocol.metric_names import Episodes
from protocol.metric_names import Learner as L

LEARNER = ("learner", "learner")

Figures = Mapping[tuple[str, str], Mapping[str, float]]  # (role, name) -> its latest Stats' figures


def run_status(latest: Figures, elapsed_s: float, total_steps: int, alive: int, processes: int) -> str:
    """'[  120 s] trained 5,120 / 12,000 steps  collect 310 steps/s  policy v5  lag 0.4 (max 1)
    success 0.12  alive 4/4': the learner's progress, every actor's collection rate summed."""
    learner = latest.get(LEARNER, {})
    collect = sum(figures.get(A.STEPS_PER_S, 0.0) for (role, _), figures in latest.items() if role == "actor")
    return (f"[{elapsed_s:5.0f} s] trained {learner.get(L.ENV_STEPS, 0.0):,.0f} / {total_steps:,} steps  "
            f"collect {collect:.0f} steps/s  policy v{learner.get(L.VERSION, 0.0):.0f}  "
            f"lag {learner.get(L.LAG_MEAN, 0.0):.1f} (max {learner.get(L.LAG_MAX, 0.0):.0f})  "
            f"success {learner.get(Episodes.RECENT_SUCCESS_RATE, 0.0):.2f}  alive {alive}/{processes}")


def mask_refusals(figures: Mapping[str, float]) -> str:
    """'refused 12 (deadline 10, timeout 2) ': mask requests that brought no mask, by kind."""
    kinds = {k[len(A.MASK_ERROR_PREFIX):]: int(v) for k, v in figures.items()
             if k.startswith(A.MASK_ERROR_PREFIX) and v}
    if not kinds:
        return "refused 0 "
    detail = ", ".join(f"{kind} {n}" for kind, n in sorted(kinds.items(), key=lambda kv: -kv[1]))
    return f"refused {sum(kinds.values())} ({detail}) "


def all_mask_refusals(latest: Figures) -> str:
    """'masks refused 12 (deadline 12)' summed over every actor, or '' when none was refused."""
    totals: dict[str, float] = {}
    for (role, _), figures in latest.items():
        if role == "actor":
            for key, value in figures.items():
                if key.startswith(A.MASK_ERROR_PREFIX):
                    totals[key] = totals.get(key, 0.0) + value
    return f"masks {mask_refusals(totals).strip()}" if any(totals.values()) else ""
