"""A small study written into a real DB the way ``rac study run`` leaves it, without running one.

``seed_study`` files round 0's pi_0 and, per arm, its shared round-0 checkpoint (naming pi_0's, as
``LearningLoop.share_round0`` does) and one checkpoint per later round, each with a complete
evaluation on the study's seeds; it writes the state files the runner's steps write. The report
functions (``server.study.write_report`` / ``write_progress``) then read it all from the DB.
"""

from __future__ import annotations

import json
from pathlib import Path

from rac_core.evaluation import summarize
from rac_core.vocabulary import Protocol
from server.study import Study, StudyConfig, StudyPaths
from server.study.config import ARMS
from server.study.runner import ARMS_DIR, ROUND0, STATE_FILE, write_atomically
from storage.db import Database
from storage.repositories import checkpoints, evaluations, experiments, tasks

CONFIG = StudyConfig.from_mapping({"name": "tiny", "arms": list(ARMS), "rounds": 2, "round_budget": 100,
                                   "trials": 6, "eval_seed": 500})


def _trials(arm: str, round_index: int, n: int) -> list[dict]:
    """Deterministic trials that differ by arm and round (more success and recoveries later, for rac)."""
    bonus = {"batched": 0, "hg_dagger": 1, "rac_rule2_only": 2, "rac": 3, "dagger": 2, ROUND0: 0}[arm] * round_index
    out = []
    for i in range(n):
        progress = min(3, (i + bonus) % 4)
        out.append({"progress": progress, "success": progress == 3, "recoveries": i % 2 + bonus // 2,
                    "length": 80 + 10 * i + 5 * bonus})
    return out


def _evaluated_checkpoint(s, config: StudyConfig, exp_id: int, arm: str, round_index: int) -> int:
    ckpt = checkpoints.create_checkpoint(s, experiment_id=exp_id, path=f"{arm}-{round_index}.pt")
    trials = _trials(arm, round_index, config.trials)
    ev = evaluations.create_evaluation(s, num_trials=config.trials, checkpoint_id=ckpt.id, seed=config.eval_seed)
    for i, t in enumerate(trials):
        evaluations.add_trial(s, ev.id, seed=config.eval_seed + i, **t)
    summary = summarize([t["success"] for t in trials], [t["progress"] for t in trials],
                        [t["recoveries"] for t in trials], [t["length"] for t in trials])
    evaluations.finish_evaluation(s, ev.id, summary=summary.as_dict())
    return ckpt.id


def _row(arm: str, round_index: int, checkpoint_id: int, human_frames: int, rec: int, cor: int) -> dict:
    return {"arm": arm, "round": round_index, "checkpoint_id": checkpoint_id, "human_frames": human_frames,
            "subtask_success": [], "recovery_frames": rec, "correction_frames": cor, "interventions": rec // 10 + 1}


def seed_study(url: str, root: Path, config: StudyConfig = CONFIG, *, arms: tuple[str, ...] | None = None) -> Study:
    """The study ``config`` in the DB at ``url`` and its state files under ``root/out``; only the
    ``arms`` given (default: all) have their steps committed, the others have not started."""
    paths = StudyPaths(url, root / "frames", root / "artifacts")
    study = Study(paths, config, root / "out")
    db = Database(url)
    try:
        with db.session() as s:
            task = tasks.create_task(s, name=f"{config.name}-task", subtasks=["reach", "grasp", "place"])
            exp0 = experiments.create_experiment(s, name=f"{config.name}/{ROUND0}", task_id=task.id,
                                                 protocol=Protocol.RAC, round_budget=100, num_rounds=1,
                                                 config={"study": config.name, "arm": ROUND0})
            pi0 = _evaluated_checkpoint(s, config, exp0.id, ROUND0, 0)
            state = {"config": config.as_dict(), "round0": {"experiment_id": exp0.id,
                                                            "row": _row(ROUND0, 0, pi0, 400, 0, 0)}}
            write_atomically(study.out / STATE_FILE, json.dumps(state))
            for arm in arms if arms is not None else config.arms:
                exp = experiments.create_experiment(s, name=f"{config.name}/{arm}", task_id=task.id,
                                                    protocol=ARMS[arm][0], round_budget=100, num_rounds=2,
                                                    config={"study": config.name, "arm": arm})
                shared = checkpoints.create_checkpoint(s, experiment_id=exp.id, path="pi0.pt",
                                                       metrics={"shared_from_checkpoint": pi0})
                rows = [_row(arm, 0, shared.id, 400, 0, 0)]
                for k in range(1, config.last_round(arm) + 1):
                    # dagger's labels are all corrections: like hg_dagger, no recovery split
                    rec = 0 if arm in ("batched", "hg_dagger", "rac_rule2_only", "dagger") else 30 * k
                    rows.append(_row(arm, k, _evaluated_checkpoint(s, config, exp.id, arm, k), 400 + 100 * k,
                                     rec, 100 - rec if arm != "batched" else 0))
                write_atomically(study.out / ARMS_DIR / f"{arm}.json",
                                 json.dumps({"experiment_id": exp.id, "rows": rows}))
    finally:
        db.dispose()
    return study
