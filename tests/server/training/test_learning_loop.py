"""The learning loop end to end on small data: demos, training, a RaC round, retraining, evaluation."""

from __future__ import annotations

import json

import pytest

from rac_core.sim.milestones import MILESTONES
from rac_core.vocabulary import RoundStatus
from server.training.learning_loop import LearningLoop, LoopPlan
from storage.db import Database
from storage.framestore import FrameStore
from storage.models import Checkpoint, DatasetSnapshot, Episode, Round

pytestmark = pytest.mark.slow


def test_a_rac_round_adds_human_frames_and_retrains_on_the_aggregate(sqlite_url, tmp_path, rac_cli):
    training = {"policy": "sim-cpu", "policy_overrides": {"hidden": 64, "depth": 2}, "steps": 40,
                "batch_size": 32, "lr": 1e-3, "log_every": 20, "checkpoint_every": 1000, "device": "cpu"}
    plan = LoopPlan(demos=2, rounds=1, round_budget=1500, max_round_episodes=3, trials=2, eval_episode_s=3.0,
                    training=training, workers=1)
    db = Database(sqlite_url)
    said: list[str] = []
    data = tmp_path / "data"  # where rac_cli's settings look
    loop = LearningLoop(db, FrameStore(data / "frames"), data / "artifacts", plan, say=said.append)
    reports = loop.run("loop-test")

    assert [r.round for r in reports] == [0, 1]
    first, second = reports
    assert first.checkpoint_id != second.checkpoint_id
    assert first.intervention_frames == 0 and second.intervention_frames > 0
    assert first.interventions is None and second.interventions >= 1  # the operator's count, round 1 only
    assert 0 <= second.interventions_completed <= second.interventions
    assert second.dataset_frames > first.dataset_frames  # D_0..1 holds the round's human frames too
    assert second.human_frames == first.human_frames + second.intervention_frames
    for r in reports:
        assert r.trials == 2
        assert set(r.milestones) == set(MILESTONES)
        assert 0.0 <= r.success <= 1.0 and len(r.subtask_success) == 3
        assert r.eval_realtime_factor > 0 and r.train_samples_per_s > 0
    with db.session() as s:
        rounds = s.query(Round).order_by(Round.index).all()
        assert [r.status for r in rounds] == [RoundStatus.TRAINED, RoundStatus.TRAINED]
        snap = s.get(DatasetSnapshot, s.get(Checkpoint, second.checkpoint_id).snapshot_id)
        assert snap.num_frames == second.dataset_frames
        # each episode names the checkpoint that drove it: none for the demos, pi_0 for round 1's roll-outs
        driven = {r.index: {e.policy_checkpoint_id for e in s.query(Episode).filter_by(round_id=r.id)} for r in rounds}
        assert driven == {0: {None}, 1: {first.checkpoint_id}}
    assert any("round 1:" in line and "human frames" in line for line in said)
    db.dispose()

    # `rac eval` on the retrained checkpoint: clean JSON on stdout, with the milestone rates
    run = rac_cli(["eval", "--checkpoint", second.checkpoint_id, "--trials", 2, "--seed", plan.eval_seed,
                   "--max-seconds", 3, "--workers", 1, "--json"])
    assert run.exit_code == 0, run.output
    out = json.loads(run.stdout)
    assert out["trials"] == 2 and set(out["milestones"]) == set(MILESTONES)
    assert out["success_rate"] == second.success and out["progress_mean"] == second.progress  # same seeds, same trials


def test_rounds_are_sized_by_what_round_0s_demos_charged(sqlite_url, tmp_path):
    from rac_core.vocabulary import Protocol
    from storage.repositories import budget, experiments

    plan = LoopPlan(demos=2, rounds=2, max_round_episodes=10, collect_episode_s=2.0, training={"policy": "tiny"})
    assert plan.round_budget is None  # the default: the paper's sizing
    db = Database(sqlite_url)
    loop = LearningLoop(db, FrameStore(tmp_path / "frames"), tmp_path / "artifacts", plan, say=lambda _m: None)
    loop.create_experiment("sized", protocol=Protocol.BATCHED_DEMOS)
    loop._collect(0, None)
    loop._collect(1, None)  # batched demos: no policy rolls out
    with db.session() as s:
        spent = budget.round_by_index(s, loop.experiment_id, 0).charged
        assert spent > 0 and experiments.get_experiment(s, loop.experiment_id).round_budget == spent  # B
        first = budget.round_by_index(s, loop.experiment_id, 1)
        assert first.budget == plan.rounds * spent  # batched spends K * B on full demos in its one round
        assert first.charged >= first.budget and first.status != RoundStatus.COLLECTING  # spent, then closed
    db.dispose()


def test_a_dagger_round_rolls_out_the_previous_checkpoint_and_trains_on_the_oracles_frames(sqlite_url, tmp_path):
    from rac_core.vocabulary import EpisodeMode, Protocol
    from storage.models import Episode
    from storage.repositories import budget

    training = {"policy": "sim-cpu", "policy_overrides": {"hidden": 64, "depth": 2}, "steps": 20,
                "batch_size": 32, "lr": 1e-3, "log_every": 10, "checkpoint_every": 1000, "device": "cpu"}
    plan = LoopPlan(demos=2, rounds=1, round_budget=600, max_round_episodes=5, trials=1, eval_episode_s=2.0,
                    collect_episode_s=4.0, training=training, workers=1)
    db = Database(sqlite_url)
    said: list[str] = []
    loop = LearningLoop(db, FrameStore(tmp_path / "frames"), tmp_path / "artifacts", plan, say=said.append)
    loop.create_experiment("dagger-test", protocol=Protocol.DAGGER)
    first = loop.run_round(0, None)
    second = loop.run_round(1, first.checkpoint_id)

    with db.session() as s:
        rnd = budget.round_by_index(s, loop.experiment_id, 1)
        episodes = s.query(Episode).filter_by(round_id=rnd.id).all()
        # pi_0 drives 240 ticks alone; after ticks 0, 32, ..., 224 the oracle drives 32: 240 + 8 x 32 =
        # 496 frames charged per episode until the 600-frame budget is, the oracle's 256 human frames
        assert len(episodes) == 2 and rnd.charged == sum(e.length for e in episodes) == 992
        assert all(e.policy_checkpoint_id == first.checkpoint_id and e.mode == EpisodeMode.INTERVENTION
                   and e.intervened and e.length == 496 and e.human_frames == 256 for e in episodes)
        assert rnd.status == RoundStatus.TRAINED
    # every oracle frame is a human frame on the study's axis, and every one is in pi_1's dataset
    assert second.intervention_frames == 512 and second.human_frames == first.human_frames + 512
    assert second.dataset_frames == first.dataset_frames + 512
    assert second.interventions == 0  # the oracle never took over
    assert any(line.startswith("round 1:") and "16 oracle segments" in line for line in said)
    db.dispose()
