"""Evaluation statistics: Wilson and t intervals, milestone rates, and the self-recovery counter."""

from __future__ import annotations

import pytest

from rac_core.errors import InvalidInput
from rac_core.evaluation import RecoveryCounter, mean_interval, milestone_rates, summarize, wilson_interval


def test_wilson_interval_matches_known_values():
    # 8 successes out of 10: Wilson 95% interval (0.490, 0.943)
    iv = wilson_interval(8, 10)
    assert iv.estimate == 0.8
    assert iv.low == pytest.approx(0.4902, abs=1e-4) and iv.high == pytest.approx(0.9433, abs=1e-4)
    zero = wilson_interval(0, 50)
    assert zero.low == 0.0 and 0.0 < zero.high < 0.08  # never a degenerate [0, 0] at p = 0
    with pytest.raises(InvalidInput):
        wilson_interval(3, 2)


def test_wilson_interval_matches_the_textbook_values():
    # (moved here from the dashboard's and the sim CLI's tests: they now call this implementation)
    five = wilson_interval(5, 10)
    assert (five.low, five.high) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    none = wilson_interval(0, 10)
    assert none.low == 0.0 and none.high == pytest.approx(0.2775, abs=1e-4)  # never zero-width at 0/n
    assert wilson_interval(10, 10).high == 1.0
    most = wilson_interval(95, 100)
    assert most.low == pytest.approx(0.888, abs=1e-3) and most.high == pytest.approx(0.978, abs=1e-3)
    with pytest.raises(InvalidInput):
        wilson_interval(0, 0)  # no trials: no rate, and no interval either


def test_mean_interval_uses_student_t():
    iv = mean_interval([1.0, 2.0, 3.0, 4.0])
    assert iv.estimate == 2.5
    # t(0.975, 3) = 3.1824, s = 1.291, s/sqrt(4) = 0.6455
    assert iv.high - iv.estimate == pytest.approx(3.1824 * 0.6455, rel=1e-3)
    assert mean_interval([2.0]) == type(iv)(2.0, 2.0, 2.0)  # a single value: zero width
    s = summarize([True, False, True], [3, 1, 3], [1, 0, 2], [100, 200, 300])
    assert s.success.estimate == pytest.approx(2 / 3) and s.recoveries_mean == 1 and s.length_mean == 200


def test_milestone_rates_count_trials_that_got_at_least_that_far():
    names = ("grasp", "carry", "place")
    rates = milestone_rates([-1, 0, 2, 1, 2], names)
    assert list(rates) == list(names)
    assert [rates[n].estimate for n in names] == [4 / 5, 3 / 5, 2 / 5]  # >= 0, >= 1, >= 2
    assert rates["carry"] == wilson_interval(3, 5)
    assert [r.estimate for r in milestone_rates([-1, -1], names).values()] == [0.0, 0.0, 0.0]
    assert milestone_rates([2], names)["place"].high == 1.0
    assert milestone_rates([], names) == {}
    with pytest.raises(InvalidInput):
        milestone_rates([0, 3], names)  # no milestone 3
    with pytest.raises(InvalidInput):
        milestone_rates([-2], names)


def test_recovery_counter_counts_returns_to_the_start_region_not_the_first_approach():
    inside_trace = [True] * 10 + [False] * 50 + [True] * 5 + [False] * 10 + [True] * 5 + [False] * 60 + [True] * 3
    counter = RecoveryCounter(lambda k, obs: obs, min_outside_ticks=45)
    for obs in inside_trace:
        counter.update(0, 0, obs)
    # leaving for 50 ticks then returning counts; a 10-tick excursion does not; 60 ticks out counts
    assert counter.recoveries == 2
    counter.reset()
    for i, obs in enumerate([True] * 5 + [False] * 50 + [True] * 5):
        counter.update(0, 1 if i >= 30 else 0, obs)  # progress in between: a new sub-task, no recovery
    assert counter.recoveries == 0
