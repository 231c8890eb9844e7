"""Bounded waits on a condition: the only way a test here lets time pass."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: the bound of a test's wait for something that will happen: generous, since a wait returns as
#: soon as its condition holds, and a CI machine at a load of 9 took over 10 s where a quiet one
#: takes 1
WAIT = 30.0


def wait_for(
    condition: Callable[[], T],
    timeout: float = 10.0,
    what: str = "condition",
    interval: float = 0.02,
) -> T:
    """Poll ``condition`` until it returns something truthy and return it; fail after ``timeout`` s.

    >>> wait_for(lambda: [1], what="a list")
    [1]
    """
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def holds(
    condition: Callable[[], object],
    seconds: float,
    what: str = "condition",
    interval: float = 0.02,
    explain: Callable[[], object] | None = None,
) -> None:
    """Check that ``condition`` stays truthy for ``seconds``: the "nothing more comes" check, made
    after a positive one (a wait that must last, checked all along rather than at its end).

    >>> holds(lambda: True, 0.05, what="truth")
    """
    deadline = time.monotonic() + seconds
    while True:
        if not condition():
            detail = f": {explain()}" if explain is not None else ""
            raise AssertionError(f"{what} stopped holding{detail}")
        if time.monotonic() > deadline:
            return
        time.sleep(interval)
