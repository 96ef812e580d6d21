"""Tallies: Prometheus bucket semantics (upper bounds inclusive), counts and sums a reader can trust."""

from __future__ import annotations

import threading

from rac_core.tally import Tally


def test_a_value_on_a_bound_falls_in_that_bucket_and_the_rest_above_every_bound():
    tally = Tally((1.0, 2.0, 4.0))
    for v in (0.5, 1.0, 1.5, 2.0, 3.9, 4.0, 9.0):
        tally.observe(v)
    reading = tally.read()
    assert reading.counts == (2, 2, 2, 1)
    assert reading.cumulative() == [(1.0, 2), (2.0, 4), (4.0, 6), (float("inf"), 7)]
    assert reading.count == 7 and abs(reading.total - 21.9) < 1e-12


def test_a_reader_on_another_thread_never_sees_counts_go_down():
    tally = Tally((0.5,))
    stop = threading.Event()

    def write():
        while not stop.is_set():
            tally.observe(0.25)

    writer = threading.Thread(target=write)
    writer.start()
    try:
        seen = [tally.read().count for _ in range(2000)]
    finally:
        stop.set()
        writer.join()
    assert seen == sorted(seen) and seen[-1] > 0
