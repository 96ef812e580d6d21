"""`rac collect --round k` runs pi_(k-1) by default, and refuses what would charge the wrong policy."""

from __future__ import annotations

import json

import pytest

from rac_core.vocabulary import RoundStatus
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Episode
from storage.repositories import budget
from tests.server.sim_round import collected_round0, train_queued

pytestmark = pytest.mark.slow


def _round_episodes(db: Database, experiment_id: int, index: int) -> list[tuple[int, int | None]]:
    with db.session() as s:
        rnd = budget.round_by_index(s, experiment_id, index)
        return [(e.id, e.policy_checkpoint_id) for e in s.query(Episode).filter_by(round_id=rnd.id).order_by(Episode.id)]


def _one_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


def test_round_1_waits_for_pi0_then_runs_it_by_default(tmp_path, sqlite_url, rac_cli):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "data" / "frames")
    exp_id = collected_round0(db, store)
    with db.session() as s:
        budget.open_round(s, exp_id)
    collect = ["collect", "--experiment", exp_id, "--round", 1, "--episodes", 1, "--max-seconds", 1,
               "--cameras", "none"]

    waiting = rac_cli(collect)  # round 0's job is still queued: pi_0 does not exist
    assert waiting.exit_code == 2
    line = _one_line(waiting)
    assert "round 0 (id 1) of experiment 1 is still training (job 1 queued)" in line and "--baseline" in line
    assert _round_episodes(db, exp_id, 1) == []  # nothing charged to any policy

    checkpoint_id, _ = train_queued(db, store, tmp_path / "data" / "artifacts", exp_id)
    ran = rac_cli(collect + ["--json"])
    assert ran.exit_code == 0, ran.output
    assert json.loads(ran.stdout)["checkpoint_id"] == checkpoint_id
    assert [c for _, c in _round_episodes(db, exp_id, 1)] == [checkpoint_id]
    text = rac_cli(collect)
    assert text.exit_code == 0 and f"policy: flow-mlp[sim-cpu] checkpoint {checkpoint_id}, step 4" in text.output


def test_the_baseline_is_there_when_asked_for(tmp_path, sqlite_url, rac_cli):
    db = Database(sqlite_url)
    exp_id = collected_round0(db, FrameStore(tmp_path / "data" / "frames"))
    with db.session() as s:
        budget.open_round(s, exp_id)
    ran = rac_cli(["collect", "--experiment", exp_id, "--round", 1, "--episodes", 1, "--max-seconds", 1,
                   "--cameras", "none", "--baseline"])
    assert ran.exit_code == 0, ran.output
    assert "policy: the weak scripted baseline (--baseline)" in ran.output
    assert [c for _, c in _round_episodes(db, exp_id, 1)] == [None]
    both = rac_cli(["collect", "--experiment", exp_id, "--round", 1, "--baseline", "--checkpoint", 1])
    assert both.exit_code == 2 and "give one" in _one_line(both)


def test_a_closed_or_trained_round_is_refused_in_one_line(tmp_path, sqlite_url, rac_cli):
    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "data" / "frames")
    exp_id = collected_round0(db, store)
    before = _round_episodes(db, exp_id, 0)
    closed = rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--episodes", 1])
    assert closed.exit_code == 2
    assert "round 0 (id 1) of experiment 1 is closed: nothing more is collected into it" in _one_line(closed)
    train_queued(db, store, tmp_path / "data" / "artifacts", exp_id)
    with db.session() as s:
        assert budget.round_by_index(s, exp_id, 0).status == RoundStatus.TRAINED
    trained = rac_cli(["collect", "--experiment", exp_id, "--round", 0, "--episodes", 1, "--baseline"])
    assert trained.exit_code == 2 and "is trained: nothing more is collected" in _one_line(trained)
    assert _round_episodes(db, exp_id, 0) == before
