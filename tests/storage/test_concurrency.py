"""Eight station processes charge one round at once, on SQLite and PostgreSQL.

Each process starts and finishes episodes until the round refuses it. Afterwards the
ledger total equals ``Round.charged`` and the sum of the charged episodes' lengths,
nothing is charged twice, no episode started after the round closed, and only
episodes that were already running at the close overspend the budget.
"""

from __future__ import annotations

import datetime as dt
import multiprocessing
import random
import time
import traceback
from collections import Counter
from typing import Any

import pytest
from sqlalchemy import select

from rac_core.budget import episode_accounting
from rac_core.errors import Conflict
from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome, Protocol, RoundStatus
from storage.db import Database
from storage.models import BudgetEntry, Episode, Experiment, Task, utcnow
from storage.repositories import budget

PROCESSES = 8
ROUND_BUDGET = 3000  # frames; small so the round closes while every process is busy


def station(url: str, round_id: int, seed: int, barrier: Any, out: Any) -> None:
    """One station process; reports its episodes, or the error that stopped it."""
    try:
        out.put(_record_until_refused(url, round_id, seed, barrier))
    except BaseException:  # noqa: BLE001 - the parent asserts on it
        out.put({"seed": seed, "error": traceback.format_exc()})


def _record_until_refused(url: str, round_id: int, seed: int, barrier: Any) -> dict[str, Any]:
    """Start, record for a moment, finish; repeat until the round refuses a start."""
    rng = random.Random(seed)
    db = Database(url)
    with db.session() as s:  # connect and warm up before the race starts
        budget.get_round(s, round_id)
    barrier.wait(timeout=120)  # all stations start together, or there is no race to test
    finished: list[dict[str, Any]] = []
    refused_at: dt.datetime | None = None
    try:
        while True:
            try:
                with db.session() as s:
                    episode_id = budget.start_episode(s, round_id, mode=EpisodeMode.INTERVENTION).id
            except Conflict:
                refused_at = utcnow()
                break
            length = rng.randint(20, 90)
            kind = rng.random()
            intervened = kind < 0.8  # most episodes charge; some are policy-only successes/failures
            human = rng.randint(1, length) if intervened else 0
            outcome = Outcome.SUCCESS if kind < 0.9 else Outcome.FAILURE
            figures = dict(outcome=outcome, progress=1, length=length, human_frames=human, intervened=intervened)
            # The station reads its round (to show the budget) and finishes in the same
            # transaction, holding on to the round object meanwhile, as a route handler would.
            with db.session() as s:
                rnd = budget.get_round(s, round_id)
                time.sleep(rng.uniform(0.0, 0.004))  # e.g. writing the episode's segments
                budget.finish_episode(s, episode_id, **figures)
                assert rnd.charged >= rnd.budget or rnd.status == RoundStatus.COLLECTING
            if rng.random() < 0.25:  # a retried request (e.g. after a timeout) must not charge again
                with db.session() as s:
                    budget.finish_episode(s, episode_id, **figures)
            charge = episode_accounting(
                EpisodeMode.INTERVENTION,
                length=length,
                human_frames=human,
                intervened=intervened,
                success=outcome == Outcome.SUCCESS,
            ).charged
            finished.append({"episode_id": episode_id, "charge": charge})
    finally:
        db.dispose()
    return {"seed": seed, "finished": finished, "refused_at": refused_at}


def _round(db: Database) -> int:
    with db.session() as s:
        task = Task(name="conc", subtasks=["a"])
        s.add(task)
        s.flush()
        exp = Experiment(name="conc", task_id=task.id, protocol=Protocol.RAC, round_budget=ROUND_BUDGET, num_rounds=2)
        s.add(exp)
        s.flush()
        budget.close_round(s, budget.open_round(s, exp.id).id)
        return budget.open_round(s, exp.id).id


@pytest.mark.slow
def test_eight_processes_charge_one_round_exactly(db):
    round_id = _round(db)
    # fresh processes, none holding the parent's connections; forked from a server that imported this
    # module once, so the eight cost one interpreter start-up, not eight
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([__name__])
    barrier = ctx.Barrier(PROCESSES)
    out = ctx.Queue()
    procs = [ctx.Process(target=station, args=(db.url, round_id, seed, barrier, out)) for seed in range(PROCESSES)]
    for p in procs:
        p.start()
    results = [out.get(timeout=300) for _ in procs]
    errors = [r["error"] for r in results if "error" in r]
    assert not errors, errors[0]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0

    finished = [f for r in results for f in r["finished"]]
    expected = {f["episode_id"]: f["charge"] for f in finished}
    assert len(expected) == len(finished), "an episode id was handed out twice"
    assert sum(1 for r in results if r["refused_at"] is not None) == PROCESSES

    with db.session() as s:
        rnd = budget.get_round(s, round_id)
        entries = list(s.scalars(select(BudgetEntry).where(BudgetEntry.round_id == round_id).order_by(BudgetEntry.id)))
        episodes = {e.id: e for e in s.scalars(select(Episode).where(Episode.round_id == round_id))}
        summary = budget.budget_summary(s, round_id)
        with pytest.raises(Conflict):
            budget.start_episode(s, round_id, mode=EpisodeMode.INTERVENTION)

    assert rnd.status == RoundStatus.CLOSED and rnd.closed_at is not None
    # Exact totals: ledger == Round.charged == what the stations' episodes owed.
    ledger = sum(e.frames for e in entries)
    assert ledger == rnd.charged == sum(expected.values()) == budget_total(entries)
    assert rnd.charged >= ROUND_BUDGET
    # Nothing charged twice, and only episodes that owe a charge have a ledger row.
    counts = Counter(e.episode_id for e in entries)
    assert all(n == 1 for n in counts.values())
    assert set(counts) == {i for i, c in expected.items() if c > 0}
    assert all(e.frames == expected[e.episode_id] == episodes[e.episode_id].length for e in entries)
    # Every episode finished; none started after the close; refusals only came after it.
    assert set(episodes) == set(expected)
    assert all(e.status == EpisodeStatus.COMPLETE for e in episodes.values())
    assert all(e.started_at < rnd.closed_at for e in episodes.values())
    assert all(r["refused_at"] >= rnd.closed_at for r in results)
    # The charge that reached the budget closed the round; anything past it came from
    # episodes that had started before the close.
    running = 0
    closing = None
    for n, entry in enumerate(entries):
        if running < ROUND_BUDGET <= running + entry.frames:
            closing = n
        running += entry.frames
    assert closing is not None
    for entry in entries[closing + 1 :]:
        assert episodes[entry.episode_id].started_at < rnd.closed_at
    assert summary.overspend == rnd.charged - ROUND_BUDGET
    assert summary.overspend == sum(e.frames for e in entries[closing:]) - (ROUND_BUDGET - sum(e.frames for e in entries[:closing]))


def budget_total(entries: list[BudgetEntry]) -> int:
    """The ledger total summed independently of the repository."""
    return sum(int(e.frames) for e in entries)
