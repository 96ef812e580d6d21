"""Study reports in the DB: what ``write_report`` / ``write_progress`` build from a study's DB rows is
what the repository gives back, number for number, on SQLite and PostgreSQL."""

from __future__ import annotations

import json

import pytest

from rac_core.errors import InvalidInput
from server.study import REPORT_JSON, write_progress, write_report
from server.study.figures import NAMES
from storage.repositories import studies
from tests.server.study_seed import CONFIG, seed_study


def test_a_finished_studys_report_is_in_the_db_as_report_json_holds_it(db, db_url, tmp_path):
    study = seed_study(db_url, tmp_path)
    report = write_report(study)
    with db.session() as s:
        row = studies.get_report(s, CONFIG.name)
        assert row.complete
        assert row.report == json.loads((study.out / REPORT_JSON).read_text()) == report
    assert [r["arm"] for r in report["rows"]].count("rac") == CONFIG.rounds + 1
    assert list(report["figures"]) == list(NAMES)
    assert all(fig["file"] == f"{name}.png" for name, fig in report["figures"].items())


def test_a_running_studys_report_holds_the_steps_done_and_is_replaced_by_the_final_one(db, db_url, tmp_path):
    study = seed_study(db_url, tmp_path, arms=("hg_dagger", "rac"))
    partial = write_progress(study)
    assert {r["arm"] for r in partial["rows"]} == {"hg_dagger", "rac"}
    assert set(partial["experiments"]) == {"round-0", "hg_dagger", "rac"}
    assert all(fig["file"] is None for fig in partial["figures"].values())  # no PNG drawn while it runs
    assert not (study.out / REPORT_JSON).exists()
    assert set(partial["figures"]["scaling"]["data"]) == {"hg_dagger", "rac"}
    with db.session() as s:
        first = studies.get_report(s, CONFIG.name)
        assert first.report == partial and not first.complete
        assert studies.report_marks(s) == {CONFIG.name: (first.updated_at, False, None)}
    with db.session() as s:  # the arms still to come are written over it, in the same row
        studies.upsert_report(s, CONFIG.name, {**partial, "rows": partial["rows"][:1]}, complete=True)
    with db.session() as s:
        [row] = studies.list_reports(s)
        assert row.id == first.id and row.complete and row.report["rows"] == partial["rows"][:1]
        assert row.updated_at >= first.updated_at


def test_a_heartbeat_marks_the_study_alive_without_rewriting_its_report(db, db_url, tmp_path):
    study = seed_study(db_url, tmp_path, arms=("rac",))
    write_progress(study)
    with db.session() as s:
        written = studies.report_marks(s)[CONFIG.name].updated_at
        assert studies.beat(s, CONFIG.name) is True
        assert studies.beat(s, "never-started") is False  # no report row: nothing to mark
    with db.session() as s:
        mark = studies.report_marks(s)[CONFIG.name]
        assert mark.updated_at == written and not mark.complete  # the page's cached report stays valid
        assert mark.heartbeat_at is not None and mark.heartbeat_at >= written
        assert [r.name for r in studies.list_reports(s)] == [CONFIG.name]


def test_an_unknown_study_and_a_nameless_report_are_refused(sqlite_db):
    with sqlite_db.session() as s:
        with pytest.raises(studies.NoStudyReport, match="'nope' has no report"):
            studies.get_report(s, "nope")
        with pytest.raises(InvalidInput):
            studies.upsert_report(s, " ", {}, complete=False)
        assert studies.list_reports(s) == [] and studies.report_marks(s) == {}


def test_the_runner_writes_the_report_after_every_finished_step_and_goes_on_when_it_fails(sqlite_db, sqlite_url,
                                                                                         tmp_path):
    import queue
    import threading

    study = seed_study(sqlite_url, tmp_path, arms=("rac",))
    written = []

    def on_step(s):
        if len(written) == 1:
            written.append("failed")
            raise RuntimeError("disk full")
        written.append(write_progress(s))

    study.on_step = on_step
    seen = []
    study.progress = seen.append
    events, stop = queue.Queue(), threading.Event()
    relay = threading.Thread(target=study._relay, args=(events, stop))
    relay.start()
    steps = [{"arm": "rac", "kind": "step", "round": k} for k in (1, 2, 3)]
    for event in (steps[0], {"arm": "rac", "kind": "advance"}, steps[1], steps[2]):
        events.put(event)
    stop.set()
    relay.join(timeout=60)
    assert not relay.is_alive() and len(seen) == 4  # every event relayed, the failed write too
    assert len(written) == 3 and written[1] == "failed"  # one write per step event, not per event
    with sqlite_db.session() as s:
        assert studies.get_report(s, CONFIG.name).report == written[2]


def test_the_runner_beats_while_it_runs_and_a_failed_beat_does_not_stop_it(sqlite_db, sqlite_url, tmp_path,
                                                                           monkeypatch):
    import queue
    import threading

    from server.study import runner
    from tests.waiting import wait_until

    monkeypatch.setattr(runner, "HEARTBEAT_S", 0.05)
    study = seed_study(sqlite_url, tmp_path, arms=("rac",))
    write_progress(study)
    beats = []

    def on_beat(s):
        beats.append(len(beats))
        if len(beats) == 2:
            raise RuntimeError("database is locked")
        with sqlite_db.session() as session:
            studies.beat(session, s.config.name)

    study.on_beat = on_beat
    events, stop = queue.Queue(), threading.Event()
    relay = threading.Thread(target=study._relay, args=(events, stop))
    relay.start()
    try:
        wait_until(lambda: len(beats) >= 4, 30, "the runner to beat on after a failed beat", every=0.02)
    finally:
        stop.set()
        relay.join(timeout=60)
    with sqlite_db.session() as s:
        assert studies.report_marks(s)[CONFIG.name].heartbeat_at is not None
