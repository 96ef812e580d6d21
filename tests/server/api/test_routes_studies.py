"""GET /api/v1/studies and /studies/{name}: a study's report, as write_report / write_progress put it
in the DB from the study's own rows, served unchanged; who may read it; 404 for an unknown study."""

from __future__ import annotations

import json

from server.study import REPORT_JSON, write_progress, write_report
from tests.server.study_seed import CONFIG, seed_study


def test_a_finished_study_is_served_as_its_report_json(app, sqlite_url, operator, supervisor, tmp_path):
    study = seed_study(sqlite_url, tmp_path / "study")
    write_report(study)
    on_disk = json.loads((study.out / REPORT_JSON).read_text())
    for caller in (supervisor, operator):  # whoever reads experiments reads studies
        got = caller.get(f"/studies/{CONFIG.name}")
        assert got.status_code == 200, got.text
        assert got.json() == on_disk
    [listed] = supervisor.get("/studies").json()
    assert listed["name"] == CONFIG.name and listed["complete"] is True
    want = {arm: CONFIG.last_round(arm) + 1 for arm in CONFIG.arms}  # every round, round 0 included
    assert {a["arm"]: (a["rounds_done"], a["rounds_total"]) for a in listed["arms"]} == {
        arm: (n, n) for arm, n in want.items()}
    assert listed["rounds_done"] == listed["rounds_total"] == sum(want.values())


def test_a_running_study_lists_the_rounds_done_so_far(sqlite_url, supervisor, tmp_path):
    study = seed_study(sqlite_url, tmp_path / "study", arms=("rac",))
    partial = write_progress(study)
    assert supervisor.get(f"/studies/{CONFIG.name}").json() == json.loads(json.dumps(partial))
    [listed] = supervisor.get("/studies").json()
    done = {a["arm"]: a["rounds_done"] for a in listed["arms"]}
    assert listed["complete"] is False
    assert done == {"batched": 0, "hg_dagger": 0, "rac_rule2_only": 0, "rac": CONFIG.rounds + 1, "dagger": 0}


def test_a_study_whose_heartbeat_went_quiet_is_listed_as_stopped(sqlite_url, supervisor, tmp_path):
    import datetime as dt

    from server.study.state import STALE_AFTER_S
    from storage.db import Database
    from storage.models import utcnow
    from storage.repositories import studies

    study = seed_study(sqlite_url, tmp_path / "study")
    write_progress(study)
    assert supervisor.get("/studies").json()[0]["state"] == "stopped"  # written, but it never beat
    db = Database(sqlite_url)
    try:
        def beat(seconds_ago: float) -> dict:
            with db.session() as s:
                studies.beat(s, CONFIG.name, utcnow() - dt.timedelta(seconds=seconds_ago))
            [listed] = supervisor.get("/studies").json()
            return listed

        alive = beat(1)
        assert alive["state"] == "running" and alive["heartbeat_at"] is not None
        assert beat(STALE_AFTER_S + 5)["state"] == "stopped"  # killed: no beat for longer than the limit
        assert beat(0)["state"] == "running"  # resumed
        write_report(study)
        assert supervisor.get("/studies").json()[0]["state"] == "complete"
    finally:
        db.dispose()


def test_an_unknown_study_is_a_404_and_the_routes_are_documented(openapi_doc, api, supervisor):
    missing = supervisor.get("/studies/nope")
    assert missing.status_code == 404 and "'nope' has no report" in missing.json()["message"]
    assert supervisor.get("/studies").json() == []
    assert api.get("/studies").status_code == 401
    paths = openapi_doc["paths"]
    one = paths["/api/v1/studies/{name}"]["get"]
    assert "404" in one["responses"] and one["responses"]["200"]["content"]["application/json"]["schema"]
    assert "/api/v1/studies" in paths


def test_the_list_reads_a_report_again_only_once_it_was_written_again(app, sqlite_url, supervisor, tmp_path,
                                                                      monkeypatch):
    from storage.repositories import studies

    study = seed_study(sqlite_url, tmp_path / "study", arms=("rac",))
    write_progress(study)
    reads = []
    real = studies.get_report
    monkeypatch.setattr(studies, "get_report", lambda s, name: reads.append(name) or real(s, name))
    first = supervisor.get("/studies").json()
    assert supervisor.get("/studies").json() == first and reads == [CONFIG.name]  # the second poll: no read
    write_progress(study)  # the study wrote it again (its next step): the next poll reads it and says so
    [now] = supervisor.get("/studies").json()
    assert reads == [CONFIG.name, CONFIG.name] and now["updated_at"] > first[0]["updated_at"]
