"""Rounds: open, close (409 when closed), protocol rules, and the budget summary after charges."""

from __future__ import annotations

from rac_core.vocabulary import EpisodeMode, Outcome, Protocol
from storage.repositories import budget


def test_open_close_and_reopen_rounds(supervisor, operator, world):
    exp_id = world.experiment(round_budget=500, num_rounds=1)
    r0 = supervisor.post(f"/experiments/{exp_id}/rounds")
    assert r0.status_code == 201 and r0.json()["index"] == 0 and r0.json()["budget"] == 500
    busy = supervisor.post(f"/experiments/{exp_id}/rounds")
    assert busy.status_code == 409 and "still collecting" in busy.json()["message"]
    closed = supervisor.post(f"/rounds/{r0.json()['id']}/close")
    assert closed.status_code == 200 and closed.json()["status"] == "closed" and closed.json()["closed_at"]
    again = supervisor.post(f"/rounds/{r0.json()['id']}/close")
    assert again.status_code == 409 and "closed" in again.json()["message"]
    r1 = supervisor.post(f"/experiments/{exp_id}/rounds", json={"budget": 250}).json()
    assert (r1["index"], r1["budget"]) == (1, 250)
    supervisor.post(f"/rounds/{r1['id']}/close")
    full = supervisor.post(f"/experiments/{exp_id}/rounds")
    assert full.status_code == 409 and "all its rounds" in full.json()["message"]
    listed = operator.get(f"/experiments/{exp_id}/rounds").json()
    assert [r["index"] for r in listed["items"]] == [0, 1] and listed["total"] == 2


def test_batched_demos_round_gets_k_times_b(supervisor, world):
    exp_id = world.experiment(protocol=Protocol.BATCHED_DEMOS, round_budget=100, num_rounds=4)
    r0 = supervisor.post(f"/experiments/{exp_id}/rounds").json()
    supervisor.post(f"/rounds/{r0['id']}/close")
    assert supervisor.post(f"/experiments/{exp_id}/rounds").json()["budget"] == 400


def test_invalid_budget_is_422_and_unknown_round_404(supervisor, world):
    exp_id = world.experiment()
    r = supervisor.post(f"/experiments/{exp_id}/rounds", json={"budget": 0})
    assert r.status_code == 422 and "budget" in r.json()["message"]
    assert supervisor.post("/experiments/777/rounds").status_code == 404
    assert supervisor.post("/rounds/777/close").status_code == 404
    assert supervisor.get("/rounds/777/budget").status_code == 404


def test_budget_summary_follows_charges_and_reports_overspend(operator, world, api_db):
    round_id = world.collecting_round(world.experiment(round_budget=300), index=1)
    with api_db.session() as s:
        running = budget.start_episode(s, round_id, mode=EpisodeMode.INTERVENTION).id
        first = budget.start_episode(s, round_id, mode=EpisodeMode.INTERVENTION).id
    summary = operator.get(f"/rounds/{round_id}/budget").json()
    assert summary == {
        "round_id": round_id,
        "status": "collecting",
        "budget": 300,
        "charged": 0,
        "remaining": 300,
        "overspend": 0,
        "charged_episodes": 0,
        "recording_episodes": 2,
    }
    with api_db.session() as s:
        budget.finish_episode(s, first, outcome=Outcome.SUCCESS, progress=3, length=320, human_frames=90, intervened=True)
    closed = operator.get(f"/rounds/{round_id}/budget").json()
    assert (closed["status"], closed["charged"], closed["remaining"], closed["overspend"]) == ("closed", 320, 0, 20)
    with api_db.session() as s:
        budget.finish_episode(s, running, outcome=Outcome.FAILURE, progress=1, length=50, human_frames=10, intervened=True)
    late = operator.get(f"/rounds/{round_id}/budget").json()
    assert (late["charged"], late["overspend"], late["charged_episodes"], late["recording_episodes"]) == (370, 70, 2, 0)
    assert operator.get(f"/rounds/{round_id}").json()["charged"] == 370


def test_closing_a_round_that_already_has_two_queued_jobs_reuses_them(supervisor, world):
    # schemathesis: POST /training-jobs twice for a collecting round, then closing it, got a 500
    # (the close's "a queued job of the round is returned" expected at most one)
    exp_id = world.experiment(round_budget=500, num_rounds=1)
    r0 = supervisor.post(f"/experiments/{exp_id}/rounds").json()
    queued = [supervisor.post("/training-jobs", json={"experiment_id": exp_id, "round_id": r0["id"],
                                                       "config": {"lr": lr}}) for lr in (1e-3, 1e-4)]
    assert [r.status_code for r in queued] == [201, 201]
    closed = supervisor.post(f"/rounds/{r0['id']}/close")
    assert closed.status_code == 200 and closed.json()["status"] == "closed"
    jobs = supervisor.get("/training-jobs", params={"experiment_id": exp_id}).json()["items"]
    assert sorted(j["id"] for j in jobs) == sorted(r.json()["id"] for r in queued)  # no third job queued
    assert {j["status"] for j in jobs} == {"queued"}
