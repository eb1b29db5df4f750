"""How long work still takes, estimated and said one way by every role and command.

The learner's update (``learner/update_progress.py``), the launcher's status line and the
commands' progress bars (``deploy/progress_bars.py``) all estimate what is left from what is
done so far at the pace so far, and write it as ``about 4 min left``.
"""

from __future__ import annotations


def time_left(elapsed_s: float, done: float, total: float) -> float | None:
    """Seconds left at the pace so far (``elapsed_s`` for ``done`` of ``total``); None before any is done."""
    if done <= 0 or total <= 0:
        return None
    return max(elapsed_s / done * max(total - done, 0.0), 0.0)


def duration(seconds: float) -> str:
    """'40 s', '4 min', '1 h 5 min': rounded as an estimate deserves."""
    seconds = max(float(seconds), 0.0)
    if seconds < 10:
        return f"{seconds:.0f} s"
    if seconds < 90:
        return f"{5 * round(seconds / 5):.0f} s"
    minutes = round(seconds / 60)
    if minutes < 90:
        return f"{minutes} min"
    return f"{minutes // 60} h {minutes % 60} min"


def about_left(seconds: float | None) -> str:
    """'about 4 min left', or 'time left not known yet' before anything is done."""
    return "time left not known yet" if seconds is None else f"about {duration(seconds)} left"
