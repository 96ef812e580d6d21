"""Evaluations whose process died: `fail_running` and `rac db recover` mark them failed, trials kept."""

from __future__ import annotations

import datetime as dt

import pytest
from typer.testing import CliRunner

from rac_core.errors import Conflict
from rac_core.vocabulary import EvaluationStatus, Protocol
from storage.db import Database
from storage.models import Evaluation, utcnow
from storage.repositories import evaluations, experiments, tasks


def _experiment(db: Database) -> int:
    with db.session() as s:
        task = tasks.create_task(s, name="eval-task", subtasks=["a"])
        return experiments.create_experiment(s, name="eval-exp", task_id=task.id, protocol=Protocol.RAC,
                                             round_budget=100, num_rounds=1).id


def _evaluation(db: Database, exp_id: int, *, trials: int = 0, age: dt.timedelta | None = None,
                finished: bool = False) -> int:
    """A running evaluation of the experiment with ``trials`` recorded trials, created ``age`` ago."""
    with db.session() as s:
        ev = evaluations.create_evaluation(s, num_trials=5, experiment_id=exp_id)
        for i in range(trials):
            evaluations.add_trial(s, ev.id, seed=i, progress=1, success=i % 2 == 0, length=100)
        if age is not None:
            ev.created_at = utcnow() - age
        if finished:
            evaluations.finish_evaluation(s, ev.id, summary={"success_rate": 1.0})
        return ev.id


def _status(db: Database, evaluation_id: int) -> tuple[EvaluationStatus, dict, int]:
    with db.session() as s:
        ev = evaluations.get_evaluation(s, evaluation_id)
        return ev.status, dict(ev.summary), len(ev.trials)


def test_fail_running_marks_interrupted_evaluations_failed_and_keeps_their_trials(db):
    exp_id = _experiment(db)
    old = _evaluation(db, exp_id, trials=2, age=dt.timedelta(hours=2))
    done = _evaluation(db, exp_id, trials=5, age=dt.timedelta(hours=3), finished=True)
    fresh = _evaluation(db, exp_id, trials=1)

    with db.session() as s:
        assert evaluations.fail_running(s, older_than=dt.timedelta(hours=1)) == [old]
    assert _status(db, old) == (EvaluationStatus.FAILED, {"error": "interrupted"}, 2)
    assert _status(db, fresh)[0] == EvaluationStatus.RUNNING, "a recent one may still be running: spared"
    assert _status(db, done) == (EvaluationStatus.COMPLETE, {"success_rate": 1.0}, 5)

    with db.session() as s:
        assert evaluations.fail_running(s) == [fresh]
        assert evaluations.fail_running(s) == []
    assert _status(db, fresh) == (EvaluationStatus.FAILED, {"error": "interrupted"}, 1)
    with db.session() as s, pytest.raises(Conflict, match="failed"):
        evaluations.add_trial(s, fresh, seed=9, progress=0, success=False, length=1)
    with db.session() as s:
        listed = evaluations.list_evaluations(s, experiment_id=exp_id, status=EvaluationStatus.RUNNING)
        assert listed.total == 0


def test_rac_db_recover_reports_the_evaluations_it_marked_failed(sqlite_url, tmp_path):
    from server.cli import db as db_cli

    db = Database(sqlite_url)
    try:
        exp_id = _experiment(db)
        old = _evaluation(db, exp_id, trials=3, age=dt.timedelta(hours=2))
        fresh = _evaluation(db, exp_id)
        args = ["recover", "--database-url", sqlite_url, "--frames-dir", str(tmp_path / "frames")]

        spared = CliRunner().invoke(db_cli.app, [*args, "--evaluations-older-than", "3600"])
        assert spared.exit_code == 0, spared.output
        assert f"marked 1 interrupted evaluation failed: {old}" in spared.output
        assert _status(db, old) == (EvaluationStatus.FAILED, {"error": "interrupted"}, 3)
        assert _status(db, fresh)[0] == EvaluationStatus.RUNNING

        rest = CliRunner().invoke(db_cli.app, args)
        assert rest.exit_code == 0, rest.output
        assert f"marked 1 interrupted evaluation failed: {fresh}" in rest.output
        assert "nothing to recover: no episode is left recording" in rest.output
        with db.session() as s:
            assert {e.status for e in s.query(Evaluation)} == {EvaluationStatus.FAILED}

        again = CliRunner().invoke(db_cli.app, args)
        assert again.exit_code == 0 and "no evaluation is left running" in again.output
    finally:
        db.dispose()
