"""An experiment with two finished rounds, built through the repositories (for the dashboard tests)."""

from __future__ import annotations

from dataclasses import dataclass

from rac_core.vocabulary import EpisodeMode, LabeledBy, Outcome, Protocol, SegmentKind
from storage.db import Database
from storage.repositories import budget, checkpoints, episodes, evaluations, experiments, jobs, segments, tasks

SUCCESSES = {0: 3, 1: 7}  # successes out of TRIALS per round's evaluated checkpoint
TRIALS = 10
DEMO_FRAMES = 300  # per round-0 demo (two of them)
HUMAN = (20, 40)  # recovery, correction frames per round-1 intervention (three of them)
EXCLUDED_HUMAN = 500  # human frames of round 1's excluded episode (spent all the same)


@dataclass(frozen=True)
class History:
    experiment_id: int
    experiment_name: str
    excluded_episode: int
    job_id: int


def build_history(db: Database, name: str = "dash-exp") -> History:
    """Round 0: two demos; round 1: three interventions (+ one excluded); an evaluation per round."""
    with db.session() as s:
        task = tasks.create_task(s, name=f"{name}-task", subtasks=["insert_block", "seat_cap", "place_on_platform"])
        exp = experiments.create_experiment(s, name=name, task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=100_000, num_rounds=2)
        round_ids = {}
        for index in (0, 1):
            rnd = budget.open_round(s, exp.id)
            round_ids[index] = rnd.id
            if index == 0:
                for _ in range(2):
                    ep = budget.start_episode(s, rnd.id, mode=EpisodeMode.DEMO, seed=1)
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
        job = jobs.enqueue_job(s, experiment_id=exp.id, config={"steps": 300})
        job.progress = {"step": 300, "loss": 0.05,
                        "history": [{"step": k, "loss": 1.0 / (1 + k / 30)} for k in range(0, 301, 30)]}
        return History(exp.id, name, bad.id, job.id)
