"""A simulated experiment whose round 0 was collected and trained by the product's own code.

``run_collection`` records scripted demonstrations, closing the round queues its training job and
the ``TrainingWorker`` trains it into a registered checkpoint (``sim-cpu``, a few steps): what a
researcher's round 0 is, only small.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rac_core.vocabulary import Protocol
from server.station.collect import CollectPlan, run_collection
from server.training.worker import TrainingWorker, WorkerConfig
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget, experiments, tasks


def tiny_training(steps: int) -> dict:
    """An experiment's ``config.training`` that trains ``steps`` small steps, logging each one."""
    return {"policy": "sim-cpu", "steps": steps, "batch_size": 8, "log_every": 1, "checkpoint_every": steps}


@dataclass(frozen=True)
class TrainedRound0:
    experiment_id: int
    checkpoint_id: int
    job_id: int


def collected_round0(db: Database, store: FrameStore, *, steps: int = 4, demos: int = 2, seconds: float = 2.0,
                     round_budget: int = 100_000) -> int:
    """A new RaC experiment whose round 0 holds ``demos`` scripted demos and is closed: its training
    job is queued. Returns the experiment's id."""
    with db.session() as s:
        n = len(experiments.list_experiments(s, offset=0, limit=1000).items)
        task = tasks.create_task(s, name=f"assembly-{n}", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name=f"exp-{n}", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=round_budget, num_rounds=3,
                                            config={"training": tiny_training(steps)})
        budget.open_round(s, exp.id)
        exp_id = exp.id
    run_collection(db, store, CollectPlan(experiment_id=exp_id, round_index=0, episodes=demos, max_episode_s=seconds))
    with db.session() as s:
        budget.close_round(s, budget.round_by_index(s, exp_id, 0).id)  # queues its training job
    return exp_id


def train_queued(db: Database, store: FrameStore, artifacts: Path, experiment_id: int) -> tuple[int, int]:
    """Run the experiment's queued job with the worker: (checkpoint id, job id)."""
    outcome = TrainingWorker(db, store, artifacts, WorkerConfig(heartbeat_s=0.5, device="cpu")).run_once(
        experiment_id=experiment_id)
    assert outcome is not None and outcome.status == "succeeded", outcome
    return outcome.checkpoint_id, outcome.job_id


def trained_round0(db: Database, store: FrameStore, artifacts: Path, *, steps: int = 4, demos: int = 2,
                   seconds: float = 2.0, round_budget: int = 100_000) -> TrainedRound0:
    """Round 0 of a new RaC experiment: ``demos`` scripted demos, trained by the worker; no round 1 yet."""
    exp_id = collected_round0(db, store, steps=steps, demos=demos, seconds=seconds, round_budget=round_budget)
    checkpoint_id, job_id = train_queued(db, store, artifacts, exp_id)
    return TrainedRound0(exp_id, checkpoint_id, job_id)

