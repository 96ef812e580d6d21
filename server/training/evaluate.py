"""Seeded policy evaluation in the simulator (``rac eval``), written to the DB with its trials.

Each trial resets the sim from seed ``seed + i`` and runs the policy alone (``eval`` mode: no
human), faster than real time. ``evaluate_checkpoint`` rolls the trials out in lock-step batches
over the machine's cores (``rac_core.sim.batch_eval``); ``run_trials`` is the one-at-a-time loop
through the station loop's virtual clock, which the batched evaluator reproduces seed for seed.
Per trial it records progress, success, rollout length, the policy's own recoveries (see
``rac_core.evaluation.RecoveryCounter``) and the furthest milestone; the evaluation row gets the
summary with a 95% Wilson interval for success, a 95% interval for mean progress and the rate
of every milestone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rac_core.arbitration import ArbitrationMode
from rac_core.evaluation import EvaluationSummary, RecoveryCounter, milestone_rates, summarize
from rac_core.runtime import ChunkRunnerConfig, Policy, PolicyMetadata, request_point
from rac_core.sim.batch_eval import CheckpointSource, RolloutSettings, TrialResult, run_parallel
from rac_core.sim.milestones import MILESTONES, MilestoneSubscriber
from rac_core.station import EPISODE_LIMIT_S, EpisodeSpec, StationConfig, StationLoop, Subscriber
from rac_core.vocabulary import EvaluationStatus, Outcome
from server.station.checkpoint_policy import checkpoint_file
from storage.db import Database
from storage.repositories import evaluations

__all__ = ["TrialResult", "checkpoint_file", "evaluate_checkpoint", "run_trials", "summary_dict"]


class _Recoveries(Subscriber):
    def __init__(self, counter: RecoveryCounter) -> None:
        self.counter = counter

    def on_episode_start(self, spec, first) -> None:
        self.counter.reset()

    def on_step(self, record) -> None:
        self.counter.update(record.frame.subtask, record.frame.progress, record.observation)


def run_trials(policy: Policy, *, trials: int, seed: int = 0, max_episode_s: float = EPISODE_LIMIT_S, backend=None,
               on_trial: Callable[[TrialResult], None] | None = None,
               request_at: int | None = None) -> list[TrialResult]:
    """Roll ``policy`` out ``trials`` times in the sim from seeds ``seed .. seed + trials - 1``.

    ``request_at``: actions executed from each chunk before the next is inferred (None: the
    policy's own, ``rac_core.runtime.request_point``).
    """
    from rac_core.sim.env import SimBackend, SimConfig
    from rac_core.sim.expert import ScriptedExpert

    runner = ChunkRunnerConfig(request_at=request_at)  # refuses a bad request_at before anything starts
    own = backend is None
    backend = backend or SimBackend(SimConfig(episode_seconds=max_episode_s))
    if not backend.is_connected:
        backend.connect()
    judge = ScriptedExpert(backend)  # only its start-region test is used, never its actions
    counter = RecoveryCounter(lambda k, obs: judge.in_start_region(min(k, 2), obs))
    milestones = MilestoneSubscriber(backend)
    loop = StationLoop(backend, policy=policy, config=StationConfig(control_hz=backend.control_hz, realtime=False,
                                                                    max_episode_s=max_episode_s,
                                                                    runner=runner),
                       subscribers=[_Recoveries(counter), milestones])
    results = []
    try:
        for i in range(trials):
            summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=seed + i))
            result = TrialResult(seed + i, summary.outcome == Outcome.SUCCESS, summary.progress, summary.length,
                                 counter.recoveries, summary.failure_reason, milestones.furthest)
            results.append(result)
            if on_trial is not None:
                on_trial(result)
    finally:
        loop.stop()
        if own:
            backend.close()
    return results


def summary_dict(results: list[TrialResult]) -> tuple[EvaluationSummary, dict]:
    """The summary of a list of trials, and its flat form with the milestone rates (name ->
    {"rate", "low", "high"}, 95% Wilson) as stored with an evaluation."""
    summary = summarize([r.success for r in results], [r.progress for r in results],
                        [r.recoveries for r in results], [r.length for r in results])
    rates = milestone_rates([r.milestone for r in results], MILESTONES)
    flat = {**summary.as_dict(),
            "milestones": {name: {"rate": i.estimate, "low": i.low, "high": i.high} for name, i in rates.items()}}
    return summary, flat


def _own_request_at(path: Path) -> int:
    """The request point a checkpoint's policy runs with when not told one (what its trials used)."""
    from rac_core.policy.checkpoint import load_checkpoint
    from rac_core.policy.config import PolicyConfig

    config = PolicyConfig.from_dict(load_checkpoint(path)["policy_config"])
    own = PolicyMetadata(name=config.name, chunk_size=config.chunk, request_at=config.request_at)
    return request_point(None, own, config.chunk)


def evaluate_checkpoint(db: Database, artifacts_dir: Path, checkpoint_id: int, *, trials: int, seed: int = 0,
                        max_episode_s: float = EPISODE_LIMIT_S, device: str = "cpu",
                        on_trial: Callable[[TrialResult], None] | None = None,
                        request_at: int | None = None, noise_scale: float = 1.0,
                        workers: int | None = None) -> tuple[int, EvaluationSummary, dict]:
    """Evaluate a registered checkpoint in lock-step batches; returns the evaluation id, its
    summary and the stored flat summary (with milestone rates).

    ``noise_scale`` scales the sampler's initial Gaussian noise (1: the trained distribution;
    smaller values sample closer to its mode). ``workers``: processes (default: one per core).
    """
    settings = RolloutSettings(max_episode_s=max_episode_s, request_at=request_at)
    path = checkpoint_file(db, artifacts_dir, checkpoint_id)
    with db.session() as session:
        evaluation_id = evaluations.create_evaluation(session, num_trials=trials, checkpoint_id=checkpoint_id,
                                                      seed=seed).id
    source = CheckpointSource(str(path), seed=seed, noise_scale=noise_scale, device=device)
    try:
        def record(result: TrialResult) -> None:
            with db.session() as session:
                evaluations.add_trial(session, evaluation_id, seed=result.seed, progress=result.progress,
                                      success=result.success, length=result.length, recoveries=result.recoveries,
                                      milestone=result.milestone)
            if on_trial is not None:
                on_trial(result)

        results = run_parallel(source, range(seed, seed + trials), settings, workers=workers, on_trial=record)
    except BaseException:
        with db.session() as session:
            evaluations.finish_evaluation(session, evaluation_id, summary={"error": "interrupted"},
                                          status=EvaluationStatus.FAILED)
        raise
    summary, flat = summary_dict(results)
    with db.session() as session:
        settings_row = {"max_episode_s": max_episode_s, "noise_scale": noise_scale,
                        "request_at": request_at if request_at is not None else _own_request_at(path)}
        evaluations.finish_evaluation(session, evaluation_id, summary={**flat, "settings": settings_row})
    return evaluation_id, summary, flat
