"""Waiting for something to become true: poll it, with a bound that only limits a failure."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def eventually(predicate: Callable[[], Any], timeout_s: float = 20.0, interval_s: float = 0.1, *,
               check: Callable[[], None] | None = None) -> bool:
    """Poll ``predicate`` until it is true or ``timeout_s`` has passed; -> its last answer.
    ``check`` runs between polls and may raise to give up early (a process that died)."""
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        if predicate():
            return True
        if check is not None:
            check()
        time.sleep(interval_s)
    return bool(predicate())


def wait_until(predicate: Callable[[], Any], timeout_s: float, what: str, interval_s: float = 0.1, *,
               check: Callable[[], None] | None = None) -> None:
    """:func:`eventually`, raising ``AssertionError`` naming ``what`` when it never came."""
    if not eventually(predicate, timeout_s, interval_s, check=check):
        raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
