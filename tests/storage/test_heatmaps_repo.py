"""Heatmap artifact rows on SQLite and PostgreSQL: register, list newest first, newest per round, refusals."""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import delete, select

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import HeatmapTracker
from rac_core.vocabulary import EpisodeMode, Outcome, Protocol
from storage.models import Experiment, HeatmapArtifact
from storage.repositories import budget, episodes, experiments, tasks
from storage.repositories import heatmaps as repo
from storage.repositories.heatmaps import NoHeatmap


def _experiment(session, name: str) -> int:
    task = tasks.create_task(session, name=f"task-{name}", subtasks=["a", "b"])
    exp = experiments.create_experiment(
        session, name=name, task_id=task.id, protocol=Protocol.RAC, round_budget=1_000_000, num_rounds=3
    )
    return exp.id


def _rounds(session, experiment_id: int, n: int) -> list[int]:
    """Rounds 0..n-1 of the experiment, all but the last closed."""
    ids = []
    for k in range(n):
        rnd = budget.open_round(session, experiment_id)
        ids.append(rnd.id)
        if k < n - 1:
            budget.close_round(session, rnd.id)
    return ids


def test_register_list_and_newest(db):
    with db.session() as s:
        exp = _experiment(s, "heat")
        r0, r1 = _rounds(s, exp, 2)
        a = repo.create_heatmap(s, experiment_id=exp, round_id=r0, tracker="sim", path="heatmaps/a.npz",
                                params={"stride": 2, "episode_ids": [1, 2], "sigma_px": 6.0})
        b = repo.create_heatmap(s, experiment_id=exp, round_id=r0, tracker=HeatmapTracker.SAM2, path="heatmaps/b.npz")
        c = repo.create_heatmap(s, experiment_id=exp, round_id=r1, tracker="sim", path="heatmaps/c.npz")
        ids = (a.id, b.id, c.id)
    with db.session() as s:
        row = repo.get_heatmap(s, ids[0])
        assert row.tracker == HeatmapTracker.SIM and row.round_index == 0
        assert row.params == {"stride": 2, "episode_ids": [1, 2], "sigma_px": 6.0}
        assert row.created_at.tzinfo is not None
        assert abs(row.created_at - dt.datetime.now(dt.UTC)) < dt.timedelta(minutes=5)
        page = repo.list_heatmaps(s, exp)
        assert [h.id for h in page.items] == [ids[2], ids[1], ids[0]] and page.total == 3
        assert [h.id for h in repo.list_heatmaps(s, exp, round_id=r0).items] == [ids[1], ids[0]]
        assert [h.id for h in repo.list_heatmaps(s, exp, tracker=HeatmapTracker.SAM2).items] == [ids[1]]
        assert [h.id for h in repo.list_heatmaps(s, exp, offset=1, limit=1).items] == [ids[1]]
        assert repo.newest_heatmap(s, exp).id == ids[2]
        assert repo.newest_heatmap(s, exp, round_index=0).id == ids[1]
        assert repo.newest_heatmap(s, exp, round_index=0, tracker=HeatmapTracker.SIM).id == ids[0]


def test_refusals_are_typed_and_change_nothing(db):
    with db.session() as s:
        exp = _experiment(s, "one")
        other = _experiment(s, "two")
        (r0,) = _rounds(s, exp, 1)
        (other_r0,) = _rounds(s, other, 1)
    cases = [
        (NotFound, dict(experiment_id=999, round_id=r0, tracker="sim", path="x.npz")),
        (NotFound, dict(experiment_id=exp, round_id=999, tracker="sim", path="x.npz")),
        (Conflict, dict(experiment_id=exp, round_id=other_r0, tracker="sim", path="x.npz")),
        (InvalidInput, dict(experiment_id=exp, round_id=r0, tracker="laser", path="x.npz")),
        (InvalidInput, dict(experiment_id=exp, round_id=r0, tracker="sim", path="  ")),
    ]
    for error, kwargs in cases:
        with pytest.raises(error), db.session() as s:
            repo.create_heatmap(s, **kwargs)
    with db.session() as s:
        assert s.scalars(select(HeatmapArtifact)).all() == []
        with pytest.raises(NoHeatmap, match="rac heatmap build"):
            repo.newest_heatmap(s, exp)
        with pytest.raises(NoHeatmap, match="from round 2"):
            repo.newest_heatmap(s, exp, round_index=2)
        with pytest.raises(NotFound):
            repo.newest_heatmap(s, 999)
        with pytest.raises(NotFound):
            repo.list_heatmaps(s, 999)
        with pytest.raises(NotFound):
            repo.get_heatmap(s, 999)


def test_the_check_constraint_refuses_an_unknown_tracker_in_the_database(db):
    """The tracker column is an enum with a CHECK constraint on both backends."""
    from sqlalchemy import text
    from sqlalchemy.exc import IntegrityError

    with db.session() as s:
        exp = _experiment(s, "ck")
        (r0,) = _rounds(s, exp, 1)
    with pytest.raises(IntegrityError), db.session() as s:
        s.execute(text(
            "INSERT INTO heatmap_artifacts (experiment_id, round_id, tracker, params, path, created_at) "
            "VALUES (:e, :r, 'laser', '{}', 'x.npz', :t)"
        ), {"e": exp, "r": r0, "t": dt.datetime.now(dt.UTC)})


def test_heatmaps_go_with_their_experiment(db):
    with db.session() as s:
        exp = _experiment(s, "gone")
        (r0,) = _rounds(s, exp, 1)
        repo.create_heatmap(s, experiment_id=exp, round_id=r0, tracker="sim", path="x.npz")
    with db.session() as s:
        s.execute(delete(Experiment).where(Experiment.id == exp))  # the database cascades
    with db.session() as s:
        assert s.scalars(select(HeatmapArtifact)).all() == []


def test_episodes_a_heatmap_is_built_from(db):
    with db.session() as s:
        exp = _experiment(s, "demos")
        (r0,) = _rounds(s, exp, 1)

        def demo(finish: bool = True) -> int:
            ep = budget.start_episode(s, r0, mode=EpisodeMode.DEMO)
            if finish:
                budget.finish_episode(s, ep.id, outcome=Outcome.SUCCESS, progress=2, length=10, human_frames=10,
                                      intervened=False)
            return ep.id

        used = [demo(), demo()]
        excluded = demo()
        episodes.exclude_episode(s, excluded, reason="dropped the part")
        demo(finish=False)  # still recording
        assert repo.heatmap_episode_ids(s, r0) == used
