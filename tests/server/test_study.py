"""``rac study run``: the config's checks, and a tiny study interrupted after one arm's round and resumed."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from rac_core.errors import InvalidInput
from rac_core.vocabulary import JobStatus, RoundStatus
from server.study import Study, StudyConfig
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import BudgetEntry, Checkpoint, Episode, Evaluation, Round, TrainingJob

ARMS = ["batched", "hg_dagger", "rac_rule2_only", "rac"]
CONFIG = """
name = "quick"
arms = ["batched", "hg_dagger", "rac_rule2_only", "rac"]
demos = 2
rounds = 1
round_budget = 1500
max_round_episodes = 2
trials = 2
eval_episode_s = 5.0
collect_episode_s = 30.0
workers = 1

[training]
policy = "sim-cpu"
policy_overrides = { hidden = 64, depth = 2 }
steps = 20
batch_size = 32
lr = 1e-3
log_every = 10
checkpoint_every = 1000
device = "cpu"
"""


@pytest.mark.parametrize(("raw", "field"), [
    ({"arms": ["rac"]}, "name"),
    ({"name": "s", "arms": ["rac", "dagger"]}, "arms"),
    ({"name": "s", "arms": []}, "arms"),
    ({"name": "s", "arms": ["rac"], "rounds": 0}, "rounds"),
    ({"name": "s", "arms": ["rac"], "round_budget": "many"}, "round_budget"),
    ({"name": "s", "arms": ["rac"], "eval_episode_s": -1}, "eval_episode_s"),
    ({"name": "s", "arms": ["rac"], "training": 3}, "training"),
    ({"name": "s", "arms": ["rac"], "budget": 5}, "budget"),
])
def test_a_bad_study_config_names_its_field(raw, field):
    with pytest.raises(InvalidInput) as err:
        StudyConfig.from_mapping(raw)
    assert err.value.context["field"] == field
    assert field in str(err.value)


def test_a_json_config_reads_like_a_toml_one(tmp_path):
    (tmp_path / "s.toml").write_text(CONFIG)
    toml = StudyConfig.load(tmp_path / "s.toml")
    (tmp_path / "s.json").write_text(json.dumps(toml.as_dict()))
    assert StudyConfig.load(tmp_path / "s.json") == toml
    assert toml.arms == tuple(ARMS) and toml.training["steps"] == 20


class Interrupted(Exception):
    pass


@pytest.mark.slow
def test_a_study_interrupted_after_an_arms_round_resumes_to_the_full_report(sqlite_url, tmp_path, rac_cli):
    (tmp_path / "quick.toml").write_text(CONFIG)
    config = StudyConfig.load(tmp_path / "quick.toml")
    out, data = tmp_path / "study", tmp_path / "data"  # data: where rac_cli's settings look

    def stop_after_batched(arm: str, index: int) -> None:
        if arm == "batched" and index == 1:
            raise Interrupted

    db = Database(sqlite_url)
    with pytest.raises(Interrupted):
        Study(db, FrameStore(data / "frames"), data / "artifacts", config, out, say=lambda _m: None,
              on_step=stop_after_batched).run()
    before = json.loads((out / "study-state.json").read_text())
    assert [r["round"] for r in before["arms"]["batched"]["rows"]] == [0, 1]
    db.dispose()

    run = rac_cli(["study", "run", "--config", tmp_path / "quick.toml", "--out", out, "--resume", "--json"])
    assert run.exit_code == 0, run.output
    report = json.loads(run.stdout.strip().splitlines()[-1])
    rows = report["rows"]
    assert [(r["arm"], r["round"]) for r in rows] == [(a, k) for a in ARMS for k in (0, 1)]
    assert rows[:2] == before["arms"]["batched"]["rows"]  # the finished step was kept, not redone
    by = {(r["arm"], r["round"]): r for r in rows}
    zero = [by[a, 0] for a in ARMS]
    assert len({(r["human_frames"], r["success"], r["progress"]) for r in zero}) == 1  # one pi_0, one evaluation
    for arm in ARMS:
        first = by[arm, 1]
        assert first["trials"] == 2 and 0.0 <= first["success_low"] <= first["success"] <= first["success_high"] <= 1
        assert first["progress_low"] <= first["progress"] <= first["progress_high"]
        assert len(first["subtask_success"]) == 3
        assert first["human_frames"] > by[arm, 0]["human_frames"]  # the round's human frames on top of D_0
    assert by["batched", 1]["interventions"] == 0
    for arm in ("hg_dagger", "rac_rule2_only"):
        assert by[arm, 1]["recovery_frames"] == 0  # neither recovers: they correct from where they are
    assert by["rac", 1]["interventions"] > 0 and by["rac", 1]["recovery_frames"] > 0
    for arm in ("hg_dagger", "rac_rule2_only"):
        assert (by[arm, 1]["interventions"] > 0) == (by[arm, 1]["correction_frames"] > 0)

    table = (out / "report.md").read_text()
    lines = [line for line in table.splitlines() if line.startswith("| ") and not line.startswith("| arm")]
    assert len(lines) == 8 and all(line.split("|")[1].strip() in ARMS for line in lines)
    assert f"| rac | 1 | {by['rac', 1]['human_frames']} | " in table

    db = Database(sqlite_url)
    with db.session() as s:
        jobs = s.execute(select(TrainingJob.status, func.count()).group_by(TrainingJob.status)).all()
        assert dict(jobs) == {JobStatus.SUCCEEDED: 5}  # pi_0 once, then one round per arm: nothing trained twice
        assert s.scalar(select(func.count()).select_from(Checkpoint)) == 1 + 2 * len(ARMS)
        pi0 = s.get(Checkpoint, before["round0"]["report"]["checkpoint_id"])
        shared = [c for c in s.scalars(select(Checkpoint)).all() if "shared_from_checkpoint" in c.metrics]
        assert len(shared) == len(ARMS)  # each arm's round 0 names the one pi_0
        assert {(c.path, c.metrics["shared_from_checkpoint"]) for c in shared} == {(pi0.path, pi0.id)}
        assert s.scalar(select(func.count()).select_from(Evaluation)) == 5  # pi_0 evaluated once
        for rnd in s.scalars(select(Round)).all():
            assert rnd.status == RoundStatus.TRAINED
            ledger = s.scalar(select(func.coalesce(func.sum(BudgetEntry.frames), 0))
                              .where(BudgetEntry.round_id == rnd.id))
            assert ledger == rnd.charged  # every charge once
            episodes = s.scalar(select(func.count()).select_from(Episode).where(Episode.round_id == rnd.id))
            if rnd.index == 0 and rnd.experiment_id != report["experiments"]["round-0"]:
                assert episodes == 0 and rnd.charged == 0  # arms share the demos, charged once
    db.dispose()

    again = rac_cli(["study", "run", "--config", tmp_path / "quick.toml", "--out", out])
    assert again.exit_code == 1 and "--resume" in again.output
