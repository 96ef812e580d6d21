"""An experiment with two finished rounds, built through the repositories (for the dashboard tests).

Round 0's training job is a real one: its demos' frames are in a frame store and the
``TrainingWorker`` trains them (a tiny policy, a few steps), so the job's progress is what a worker
writes (``loss_curve``), not a guess at it.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rac_core.vocabulary import Actor, EpisodeMode, LabeledBy, Outcome, Protocol, SegmentKind
from storage.db import Database
from storage.framestore import Frame, FrameStore
from storage.repositories import budget, checkpoints, episodes, evaluations, experiments, jobs, segments, tasks

SUCCESSES = {0: 3, 1: 7}  # successes out of TRIALS per round's evaluated checkpoint
TRIALS = 10
DEMO_FRAMES = 300  # per round-0 demo (two of them)
HUMAN = (20, 40)  # recovery, correction frames per round-1 intervention (three of them)
EXCLUDED_HUMAN = 500  # human frames of round 1's excluded episode (spent all the same)
TRAIN_STEPS = 6  # steps of round 0's real training job, a loss logged at each
TRAINING = {"policy": "tiny", "steps": TRAIN_STEPS, "batch_size": 8, "log_every": 1, "checkpoint_every": TRAIN_STEPS}


@dataclass(frozen=True)
class History:
    experiment_id: int
    experiment_name: str
    excluded_episode: int
    job_id: int  # round 0's training job, trained by the worker
    round1_job_id: int  # round 1's, still queued


def _demo_frames(store: FrameStore, episode_id: int, seed: int) -> None:
    """A demo's frames as the recorder writes them (the tiny policy's sizes: state 6, privileged 4)."""
    rng = np.random.default_rng(seed)
    with store.open_writer(episode_id) as writer:
        for i in range(DEMO_FRAMES):
            x = np.float32(i / DEMO_FRAMES)
            writer.append(Frame(frame_index=i, t_wall=1.7e9 + i / 60, t_sim=i / 60,
                                state=rng.normal(size=6).astype(np.float32), privileged=np.full(4, x, np.float32),
                                action=np.full(14, x, np.float32), actor=Actor.HUMAN, segment=SegmentKind.DEMO))


def build_history(db: Database, name: str = "dash-exp") -> History:
    """Round 0: two demos, trained by the worker; round 1: three interventions (+ one excluded), its job
    queued; an evaluation per round."""
    from server.training.worker import TrainingWorker, WorkerConfig

    work = tempfile.TemporaryDirectory(prefix="rac-history-")
    store = FrameStore(Path(work.name) / "frames")
    with db.session() as s:
        task = tasks.create_task(s, name=f"{name}-task", subtasks=["insert_block", "seat_cap", "place_on_platform"])
        exp = experiments.create_experiment(s, name=name, task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2, config={"training": TRAINING})
        round_ids = {}
        for index in (0, 1):
            rnd = budget.open_round(s, exp.id)
            round_ids[index] = rnd.id
            if index == 0:
                for k in range(2):
                    ep = budget.start_episode(s, rnd.id, mode=EpisodeMode.DEMO, seed=1)
                    _demo_frames(store, ep.id, seed=k)
                    budget.finish_episode(s, ep.id, outcome=Outcome.SUCCESS, progress=3, length=DEMO_FRAMES,
                                          human_frames=DEMO_FRAMES, intervened=False)
                    segments.create_segment(s, ep.id, kind=SegmentKind.DEMO, first_frame=0,
                                            last_frame=DEMO_FRAMES - 1)
            else:
                for _ in range(3):
                    ep = budget.start_episode(s, rnd.id, mode=EpisodeMode.INTERVENTION, seed=2)
                    budget.finish_episode(s, ep.id, outcome=Outcome.FAILURE, progress=1, length=200,
                                          human_frames=sum(HUMAN), intervened=True)
                    segments.create_segment(s, ep.id, kind=SegmentKind.POLICY, first_frame=0, last_frame=139)
                    segments.create_segment(s, ep.id, kind=SegmentKind.RECOVERY, first_frame=140,
                                            last_frame=140 + HUMAN[0] - 1)
                    segments.create_segment(s, ep.id, kind=SegmentKind.CORRECTION, first_frame=140 + HUMAN[0],
                                            last_frame=199)
                    # the labeller's proposal: the operator's own labels take precedence
                    segments.create_segment(s, ep.id, kind=SegmentKind.RECOVERY, first_frame=140, last_frame=199,
                                            labeled_by=LabeledBy.AUTO)
                bad = budget.start_episode(s, rnd.id, mode=EpisodeMode.INTERVENTION, seed=3)
                budget.finish_episode(s, bad.id, outcome=Outcome.FAILURE, progress=0, length=900, human_frames=EXCLUDED_HUMAN,
                                      intervened=True)
                segments.create_segment(s, bad.id, kind=SegmentKind.RECOVERY, first_frame=400, last_frame=899)
                episodes.exclude_episode(s, bad.id, reason="operator dropped the headset")
            budget.close_round(s, rnd.id)
            ckpt = checkpoints.create_checkpoint(s, experiment_id=exp.id, round_id=rnd.id, path=f"ckpt-{index}.pt")
            ev = evaluations.create_evaluation(s, checkpoint_id=ckpt.id, num_trials=TRIALS, seed=100)
            for i in range(TRIALS):
                ok = i < SUCCESSES[index]
                evaluations.add_trial(s, ev.id, seed=100 + i, progress=3 if ok else i % 3, success=ok,
                                      length=400 + 10 * i, recoveries=(i % 3) + (1 if ok else 0))
            evaluations.finish_evaluation(s, ev.id, summary={"success_rate": SUCCESSES[index] / TRIALS})
        exp_id, round1 = exp.id, round_ids[1]
    with work:  # closing the rounds queued their jobs: the worker trains round 0's, the oldest
        outcome = TrainingWorker(db, store, Path(work.name) / "artifacts",
                                 WorkerConfig(heartbeat_s=0.5, device="cpu")).run_once(experiment_id=exp_id)
    assert outcome is not None and outcome.status == "succeeded", outcome
    with db.session() as s:
        queued = [j.id for j in jobs.list_jobs(s, experiment_id=exp_id, offset=0, limit=50).items if j.round_id == round1]
    return History(exp_id, name, bad.id, outcome.job_id, queued[-1])


ONE_ROUND_DEMO_FRAMES = 2300  # per demo of build_one_round (two of them: 4,600 human frames)


def build_one_round(db: Database, name: str = "one-round") -> int:
    """An experiment with one evaluated round: two demos, its checkpoint failing all ten trials
    (success 0, Wilson [0, 0.28]; progress 0). Returns the experiment's id."""
    with db.session() as s:
        task = tasks.create_task(s, name=f"{name}-task", subtasks=["insert_block", "seat_cap", "place_on_platform"])
        exp = experiments.create_experiment(s, name=name, task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2)
        rnd = budget.open_round(s, exp.id)
        for _ in range(2):
            ep = budget.start_episode(s, rnd.id, mode=EpisodeMode.DEMO, seed=1)
            budget.finish_episode(s, ep.id, outcome=Outcome.SUCCESS, progress=3, length=ONE_ROUND_DEMO_FRAMES,
                                  human_frames=ONE_ROUND_DEMO_FRAMES, intervened=False)
        budget.close_round(s, rnd.id)
        ckpt = checkpoints.create_checkpoint(s, experiment_id=exp.id, round_id=rnd.id, path="ckpt-0.pt")
        ev = evaluations.create_evaluation(s, checkpoint_id=ckpt.id, num_trials=TRIALS, seed=100)
        for i in range(TRIALS):
            evaluations.add_trial(s, ev.id, seed=100 + i, progress=0, success=False, length=600, recoveries=0)
        evaluations.finish_evaluation(s, ev.id, summary={"success_rate": 0.0})
        return exp.id
