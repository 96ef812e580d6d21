"""Checkpoints, training jobs (enqueue, cancel a queued one) and evaluations with their trials."""

from __future__ import annotations

from rac_core.vocabulary import JobStatus
from storage.models import TrainingJob


def test_register_and_filter_checkpoints(supervisor, operator, world):
    exp_id = world.experiment()
    round_id = world.collecting_round(exp_id)
    r = supervisor.post(
        "/checkpoints",
        json={"experiment_id": exp_id, "round_id": round_id, "path": "artifacts/pi0.pt", "metrics": {"loss": 0.03}},
    )
    assert r.status_code == 201 and r.json()["metrics"] == {"loss": 0.03}
    world.checkpoint()
    assert [c["id"] for c in operator.get("/checkpoints", params={"experiment_id": exp_id}).json()["items"]] == [
        r.json()["id"]
    ]
    assert operator.get("/checkpoints", params={"round_id": round_id}).json()["total"] == 1
    assert operator.get(f"/checkpoints/{r.json()['id']}").json()["path"] == "artifacts/pi0.pt"
    assert operator.get("/checkpoints/999").status_code == 404


def test_checkpoint_references_are_checked(supervisor, world):
    exp_id = world.experiment()
    other_round = world.collecting_round()
    assert supervisor.post("/checkpoints", json={"experiment_id": 999, "path": "p"}).status_code == 404
    assert supervisor.post("/checkpoints", json={"experiment_id": exp_id, "round_id": 999, "path": "p"}).status_code == 404
    clash = supervisor.post("/checkpoints", json={"experiment_id": exp_id, "round_id": other_round, "path": "p"})
    assert clash.status_code == 409 and "is not a round of experiment" in clash.json()["message"]
    r = supervisor.post("/checkpoints", json={"experiment_id": exp_id, "path": ""})
    assert r.status_code == 422 and "body.path" in r.json()["message"]
    nan = supervisor.post(
        "/checkpoints",
        content=b'{"experiment_id": %d, "path": "p", "metrics": {"loss": 1e999}}' % exp_id,
        headers={"Content-Type": "application/json"},
    )
    assert nan.status_code == 422 and "finite" in nan.json()["message"]


def test_enqueue_list_and_cancel_jobs(supervisor, operator, world, api_db):
    exp_id = world.experiment()
    r = supervisor.post("/training-jobs", json={"experiment_id": exp_id, "config": {"steps": 100}})
    assert r.status_code == 201
    job = r.json()
    assert (job["status"], job["config"], job["claimed_by"]) == ("queued", {"steps": 100}, None)
    assert operator.post("/training-jobs", json={"experiment_id": exp_id}).status_code == 403
    assert operator.get("/training-jobs", params={"status": "queued"}).json()["total"] == 1

    cancelled = supervisor.post(f"/training-jobs/{job['id']}/cancel")
    assert cancelled.status_code == 200
    assert cancelled.json()["status"] == "failed" and "cancelled by the-supervisor" in cancelled.json()["error"]
    assert supervisor.post(f"/training-jobs/{job['id']}/cancel").status_code == 409
    assert operator.get("/training-jobs", params={"status": "queued"}).json()["total"] == 0

    running = world.job(exp_id)
    with api_db.session() as s:
        s.get(TrainingJob, running).status = JobStatus.RUNNING
    r = supervisor.post(f"/training-jobs/{running}/cancel")
    assert r.status_code == 409 and "running" in r.json()["message"]
    assert operator.get(f"/training-jobs/{running}").json()["status"] == "running"
    assert supervisor.post("/training-jobs/999/cancel").status_code == 404
    assert supervisor.post("/training-jobs", json={"experiment_id": 999}).status_code == 404
    assert operator.get("/training-jobs", params={"experiment_id": exp_id}).json()["total"] == 2


def test_evaluations_with_trials(operator, world):
    evaluation_id = world.evaluation(trials=3)
    listed = operator.get("/evaluations").json()
    assert listed["total"] == 1 and "trials" not in listed["items"][0]
    detail = operator.get(f"/evaluations/{evaluation_id}").json()
    assert detail["num_trials"] == 3 and detail["status"] == "running"
    assert [(t["seed"], t["success"], t["recoveries"]) for t in detail["trials"]] == [
        (100, False, 0),
        (101, False, 1),
        (102, True, 2),
    ]
    assert operator.get("/evaluations", params={"checkpoint_id": detail["checkpoint_id"]}).json()["total"] == 1
    assert operator.get("/evaluations", params={"status": "complete"}).json()["total"] == 0
    assert operator.get("/evaluations/999").status_code == 404


def test_an_evaluation_shows_its_trials_milestones_and_their_rates(operator, world):
    from rac_core.evaluation import wilson_interval
    from rac_core.sim.milestones import MILESTONES
    from storage.repositories import evaluations

    untracked = world.evaluation(trials=2)
    assert operator.get(f"/evaluations/{untracked}").json()["milestones"] == {}
    with world.db.session() as s:
        ev = evaluations.create_evaluation(s, checkpoint_id=world.checkpoint(), num_trials=4, seed=0)
        for i, furthest in enumerate([-1, 2, 5, None]):
            evaluations.add_trial(s, ev.id, seed=i, progress=int(furthest == 5), success=False, length=10,
                                  milestone=furthest)
        evaluation_id = ev.id
    detail = operator.get(f"/evaluations/{evaluation_id}").json()
    assert [t["milestone"] for t in detail["trials"]] == [-1, 2, 5, None]
    rates = detail["milestones"]
    assert list(rates) == list(MILESTONES)  # in task order
    # of the three trials that tracked one: two got at least to milestone 2, one to 5, none beyond
    iv = wilson_interval(2, 3)
    assert rates[MILESTONES[2]] == {"rate": iv.estimate, "low": iv.low, "high": iv.high}
    assert [rates[n]["rate"] for n in MILESTONES[:7]] == [2 / 3, 2 / 3, 2 / 3, 1 / 3, 1 / 3, 1 / 3, 0.0]
