"""The supervisor page's overview: who gets it, and the numbers it holds (DB built through the repositories)."""

from __future__ import annotations

import pytest

from rac_core.evaluation import mean_interval, wilson_interval
from server.api.supervisor import OverviewCache
from storage.repositories import jobs
from tests.webui.history import (
    DEMO_FRAMES,
    EXCLUDED_HUMAN,
    HUMAN,
    SUCCESSES,
    TRAIN_STEPS,
    TRIALS,
    build_history,
    build_one_round,
)


def test_operators_are_refused_and_say_why(operator, api):
    r = operator.get("/supervisor/overview")
    assert r.status_code == 403
    assert "supervisor role" in r.json()["message"] and "operator" in r.json()["message"]
    assert api.get("/supervisor/overview").status_code == 401


def test_the_page_and_its_script_are_served_and_nothing_else(app, api):
    import anyio
    import httpx

    async def get(path):
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            return await c.get(path)

    page = anyio.run(get, "/supervisor")
    assert page.status_code == 200 and "supervisor.js" in page.text
    assert anyio.run(get, "/supervisor/supervisor.js").status_code == 200
    missing = anyio.run(get, "/supervisor/settings.py")
    assert missing.status_code == 404 and "supervisor.js" in missing.json()["message"]
    assert anyio.run(get, "/supervisor/..%2Fvr.py").status_code == 404


def test_supervisor_sees_rounds_jobs_evaluations_and_the_curve(app, supervisor, world, api_db):
    history = build_history(api_db)
    with api_db.session() as s:
        failed = jobs.enqueue_job(s, experiment_id=history.experiment_id, config={})
        failed.status = "failed"
        failed.error = "CUDA out of memory while training round 1\nTraceback: ..."
        failed_id = failed.id
    app.state.supervisor_cache = OverviewCache(ttl_s=0)
    body = supervisor.get("/supervisor/overview").json()
    assert body["viewer"]["role"] == "supervisor" and body["users"] is None and body["tokens"] is None
    exp = next(e for e in body["experiments"] if e["id"] == history.experiment_id)
    r0, r1 = exp["rounds"]
    assert r0["episodes"]["success"] == 2 and r0["composition"]["demo"] == 2 * DEMO_FRAMES
    assert r1["episodes"] == {"success": 0, "failure": 4, "aborted": 0, "incomplete": 0, "recording": 0,
                              "excluded": 1}
    # the excluded episode's frames stay out; the operator's labels win over the labeller's
    assert r1["composition"] == {"recovery": 3 * HUMAN[0], "correction": 3 * HUMAN[1], "demo": 0}
    by_id = {j["id"]: j for j in exp["jobs"]}
    job, bad = by_id[history.job_id], by_id[failed_id]
    # the chart holds every loss the worker logged for the job, not just its latest
    with api_db.session() as s:
        logged = jobs.get_job(s, history.job_id).progress["loss_curve"]
    assert job["status"] == "succeeded" and len(logged) == TRAIN_STEPS
    assert [tuple(p) for p in job["losses"]] == [(float(k), float(v)) for k, v in logged]
    assert job["step"] == TRAIN_STEPS and job["loss"] == pytest.approx(logged[-1][1])
    assert by_id[history.round1_job_id]["status"] == "queued" and by_id[history.round1_job_id]["losses"] == []
    assert bad["status"] == "failed" and bad["error"].startswith("CUDA out of memory while training round 1")
    ev0, ev1 = exp["evaluations"]
    want = wilson_interval(SUCCESSES[1], TRIALS)
    assert ev1["round_index"] == 1 and ev1["trials"] == TRIALS
    assert ev1["success"] == pytest.approx({"estimate": want.estimate, "low": want.low, "high": want.high})
    progress = mean_interval([3.0 if i < SUCCESSES[1] else float(i % 3) for i in range(TRIALS)])
    assert ev1["progress"]["low"] == pytest.approx(progress.low)
    # the performance profile: share of trials completing at least k sub-tasks, k = 1..3
    assert [p["name"] for p in ev1["profile"]] == ["insert_block", "seat_cap", "place_on_platform"]
    assert ev1["profile"][-1]["estimate"] == pytest.approx(SUCCESSES[1] / TRIALS)
    assert [p["human_frames"] for p in exp["curve"]] == [2 * DEMO_FRAMES,
                                                        2 * DEMO_FRAMES + 3 * sum(HUMAN) + EXCLUDED_HUMAN]
    assert [p["success"]["estimate"] for p in exp["curve"]] == [SUCCESSES[0] / TRIALS, SUCCESSES[1] / TRIALS]


def test_one_evaluated_round_gets_an_x_axis_that_reads_as_numbers(app, supervisor, api_db):
    build_one_round(api_db)
    app.state.supervisor_cache = OverviewCache(ttl_s=0)
    body = supervisor.get("/supervisor/overview").json()
    (point,) = next(e for e in body["experiments"] if e["name"] == "one-round")["curve"]
    assert point["human_frames"] == 4600 and point["success"]["high"] == pytest.approx(0.28, abs=0.01)
    axis = body["curve_x"]
    labels = [label for _, label in axis["ticks"]]
    assert labels == ["0", "1k", "2k", "3k", "4k", "5k"]  # was "4.6k" five times over 4599..4601
    assert axis["lo"] == 0 and axis["lo"] < point["human_frames"] < axis["hi"]


def test_admin_also_sees_users_and_tokens_without_secrets(admin, callers):
    body = admin.get("/supervisor/overview").json()
    assert {u["name"] for u in body["users"]} >= {"the-operator", "the-supervisor", "the-admin"}
    assert {t["user"] for t in body["tokens"]} >= {"the-operator", "the-supervisor"}
    text = str(body)
    for name in ("operator", "supervisor", "admin"):
        assert callers.tokens[name] not in text
    assert "hash" not in text


def test_registered_stations_show_their_operator_and_are_not_live(supervisor, world, callers):
    sid = world.station(operator_id=callers.user_ids["operator"])
    card = next(s for s in supervisor.get("/supervisor/overview").json()["stations"] if s["id"] == sid)
    assert card["operator"] == "the-operator" and card["live"] is False and card["trouble"] == []


def test_the_experiments_are_read_again_only_when_something_changed(app, supervisor, api_db):
    from storage.repositories import episodes

    history = build_history(api_db)
    cache = app.state.supervisor_cache = OverviewCache(ttl_s=0)

    def round1():
        exp = next(e for e in supervisor.get("/supervisor/overview").json()["experiments"]
                   if e["id"] == history.experiment_id)
        return exp["rounds"][1]

    other = build_history(api_db, name="other-exp")
    assert round1()["episodes"]["excluded"] == 1 and cache.reads == 2
    assert round1()["episodes"]["excluded"] == 1 and cache.reads == 2  # nothing changed: nothing read again
    with api_db.session() as s:
        episodes.include_episode(s, history.excluded_episode)
    after = round1()
    assert cache.reads == 3 and after["episodes"]["excluded"] == 0  # that experiment only
    with api_db.session() as s:
        job = jobs.get_job(s, other.job_id)
        job.status = "running"
    round1()
    assert cache.reads == 4
    assert after["composition"]["recovery"] == 3 * HUMAN[0] + 500  # its recovery segment counts again
