"""The shared wait helpers: they return as soon as the condition holds and fail after the deadline."""

from __future__ import annotations

import time

import pytest

from tests.waiting import wait_for, wait_until


def test_wait_until_returns_once_the_condition_holds():
    calls = []
    wait_until(lambda: calls.append(1) or len(calls) >= 3, timeout=5.0, every=0.001)
    assert len(calls) == 3


def test_wait_until_fails_after_the_deadline_saying_what_it_waited_for():
    started = time.monotonic()
    with pytest.raises(AssertionError, match="the door to open"):
        wait_until(lambda: False, timeout=0.05, what="the door to open")
    assert time.monotonic() - started >= 0.05


def test_wait_for_returns_the_accepted_value_and_shows_the_last_one_on_failure():
    values = iter(range(10))
    assert wait_for(lambda: next(values), lambda v: v >= 4, timeout=5.0, every=0.001) == 4
    with pytest.raises(AssertionError, match=r"phase recovery; last seen: 'policy'"):
        wait_for(lambda: "policy", lambda v: v == "recovery", timeout=0.02, what=lambda: "phase recovery")
