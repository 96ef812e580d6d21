"""Waiting in tests: poll for a condition with a deadline, never sleep and then assert.

A sleep followed by an assert guesses how long the machine needs and fails on a loaded one.
``wait_until`` asks again until the condition holds and fails only once the deadline has passed,
saying what it waited for; ``wait_for`` does the same for a value read each time and returns it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
Message = str | Callable[[], str]  # what was waited for; a callable is asked only on failure


def wait_until(condition: Callable[[], object], timeout: float = 10.0, what: Message = "the condition",
               every: float = 0.02) -> None:
    """Call ``condition`` every ``every`` seconds until it returns something true.

    Raises ``AssertionError`` naming ``what`` when ``timeout`` seconds pass first.
    """
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what() if callable(what) else what} (waited {timeout:g} s)")
        time.sleep(every)


def wait_for(read: Callable[[], T], accept: Callable[[T], object], timeout: float = 10.0,
             what: Message = "the condition", every: float = 0.02, show: Callable[[T], object] = repr) -> T:
    """Call ``read`` until ``accept`` takes its value, and return that value.

    On timeout the ``AssertionError`` names ``what`` and shows the last value read (through ``show``).
    """
    seen: list[T] = []

    def accepted() -> object:
        seen[:] = [read()]
        return accept(seen[0])

    def message() -> str:
        return f"{what() if callable(what) else what}; last seen: {show(seen[0])}"

    wait_until(accepted, timeout, message, every)
    return seen[0]
