"""Rounds, the budget ledger and the episode lifecycle that charges it.

Every function here runs inside the caller's transaction and takes the round's row
lock first (``SELECT ... FOR UPDATE`` on PostgreSQL; on SQLite every transaction is
``BEGIN IMMEDIATE``, which serialises writers on the database lock). Because of that:

- no episode starts in a round that is not collecting;
- the charge that reaches the budget closes the round;
- episodes already running when the round closes still finish and are charged
  (the overspend is reported, human work is never thrown away);
- an episode is charged at most once (a unique ledger row per episode backs this up).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from rac_core.budget import allowed_modes, default_round_budget, episode_accounting, max_round_index, round_label
from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome, RoundStatus
from storage.models import BudgetEntry, Episode, Experiment, Round, utcnow
from storage.repositories import job_queue
from storage.repositories.common import check_milestone


@dataclass(frozen=True)
class BudgetSummary:
    """Where a round's budget stands."""

    round_id: int
    status: RoundStatus
    budget: int  # frames
    charged: int  # frames
    remaining: int  # frames, never negative
    overspend: int  # frames charged past the budget by episodes that were running at close
    charged_episodes: int
    recording_episodes: int


def _label(rnd: Round) -> str:
    """``round 0 (id 3) of experiment 1``: how messages name a round."""
    return round_label(rnd.index, rnd.id, rnd.experiment_id)


def _lock_round_if_any(session: Session, round_id: int) -> Round | None:
    # populate_existing: if the caller already holds this Round in the session, its attributes
    # were read before the lock; without a refresh, ``charged += frames`` would overwrite
    # charges other stations committed meanwhile (a lost update on PostgreSQL).
    return session.execute(
        select(Round).where(Round.id == round_id).with_for_update().execution_options(populate_existing=True)
    ).scalar_one_or_none()


def _lock_round(session: Session, round_id: int) -> Round:
    rnd = _lock_round_if_any(session, round_id)
    if rnd is None:
        raise NotFound(f"no round has id {round_id}", round_id=round_id)
    return rnd


def get_round(session: Session, round_id: int) -> Round:
    """The round with this id, or NotFound."""
    rnd = session.get(Round, round_id)
    if rnd is None:
        raise NotFound(f"no round has id {round_id}", round_id=round_id)
    return rnd


def open_round(session: Session, experiment_id: int, *, budget: int | None = None) -> Round:
    """Open the experiment's next round. Conflict while an earlier round is still collecting."""
    exp = session.execute(
        select(Experiment)
        .where(Experiment.id == experiment_id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).scalar_one_or_none()
    if exp is None:
        raise NotFound(f"experiment {experiment_id} does not exist", experiment_id=experiment_id)
    last = session.execute(
        select(Round).where(Round.experiment_id == experiment_id).order_by(Round.index.desc()).limit(1)
    ).scalar_one_or_none()
    if last is not None and last.status == RoundStatus.COLLECTING:
        raise Conflict(
            f"{round_label(last.index, last.id, experiment_id)} is still collecting; close it first",
            round_id=last.id,
        )
    index = 0 if last is None else last.index + 1
    if index > max_round_index(exp.protocol, exp.num_rounds):
        raise Conflict(
            f"experiment {experiment_id} has all its rounds (last index {max_round_index(exp.protocol, exp.num_rounds)})",
            experiment_id=experiment_id,
        )
    if budget is not None and budget <= 0:
        raise InvalidInput(f"budget must be a positive number of frames, got {budget}", budget=budget)
    rnd = Round(
        experiment_id=experiment_id,
        index=index,
        status=RoundStatus.COLLECTING,
        budget=budget if budget is not None else default_round_budget(
            exp.protocol, index, exp.round_budget, exp.num_rounds
        ),
        charged=0,
    )
    session.add(rnd)
    session.flush()
    return rnd


def _closed(session: Session, rnd: Round) -> None:
    """A round just closed: it stops taking episodes and its training job is queued."""
    rnd.status = RoundStatus.CLOSED
    rnd.closed_at = utcnow()
    session.flush()
    job_queue.enqueue(session, rnd.experiment_id, round_id=rnd.id)


def close_round(session: Session, round_id: int) -> Round:
    """Close a collecting round by hand (queues its training job). Conflict if it is not collecting."""
    rnd = _lock_round(session, round_id)
    if rnd.status != RoundStatus.COLLECTING:
        raise Conflict(f"{_label(rnd)} is {rnd.status.value}, not collecting", round_id=round_id, index=rnd.index)
    _closed(session, rnd)
    return rnd


def set_round_status(session: Session, round_id: int, status: RoundStatus, *, expect: RoundStatus) -> Round:
    """Move a round from ``expect`` to ``status`` (training bookkeeping). Conflict otherwise."""
    rnd = _lock_round(session, round_id)
    if rnd.status != expect:
        raise Conflict(
            f"{_label(rnd)} is {rnd.status.value}, expected {expect.value}", round_id=round_id, index=rnd.index
        )
    rnd.status = status
    session.flush()
    return rnd


def mark_training(session: Session, round_id: int) -> Round | None:
    """A worker starts training on the round's snapshot: a ``closed`` round becomes ``training``.

    Any other status stays (a round trained again keeps ``trained``); None for an unknown round.
    """
    rnd = _lock_round_if_any(session, round_id)
    if rnd is not None and rnd.status == RoundStatus.CLOSED:
        rnd.status = RoundStatus.TRAINING
        session.flush()
    return rnd


def mark_trained(session: Session, round_id: int) -> Round | None:
    """A checkpoint trained on the round was registered: ``closed`` or ``training`` becomes ``trained``.

    Any other status stays; None for an unknown round.
    """
    rnd = _lock_round_if_any(session, round_id)
    if rnd is not None and rnd.status in (RoundStatus.CLOSED, RoundStatus.TRAINING):
        rnd.status = RoundStatus.TRAINED
        session.flush()
    return rnd


def budget_summary(session: Session, round_id: int) -> BudgetSummary:
    """The round's budget, charged frames, remaining frames and overspend."""
    rnd = get_round(session, round_id)
    charged_episodes = session.scalar(
        select(func.count()).select_from(BudgetEntry).where(BudgetEntry.round_id == round_id)
    ) or 0
    recording = session.scalar(
        select(func.count())
        .select_from(Episode)
        .where(Episode.round_id == round_id, Episode.status == EpisodeStatus.RECORDING)
    ) or 0
    return BudgetSummary(
        round_id=rnd.id,
        status=rnd.status,
        budget=rnd.budget,
        charged=rnd.charged,
        remaining=max(0, rnd.budget - rnd.charged),
        overspend=max(0, rnd.charged - rnd.budget),
        charged_episodes=int(charged_episodes),
        recording_episodes=int(recording),
    )


def start_episode(
    session: Session,
    round_id: int,
    *,
    mode: EpisodeMode,
    station_id: int | None = None,
    operator_id: int | None = None,
    seed: int | None = None,
    initial_config: dict[str, Any] | None = None,
    policy_checkpoint_id: int | None = None,
) -> Episode:
    """Create a ``recording`` episode. Conflict if the round is not collecting or refuses the mode."""
    rnd = _lock_round(session, round_id)
    if rnd.status != RoundStatus.COLLECTING:
        raise Conflict(
            f"{_label(rnd)} is {rnd.status.value}: no episode may start in it", round_id=round_id, index=rnd.index
        )
    exp = session.get(Experiment, rnd.experiment_id)
    assert exp is not None
    modes = allowed_modes(exp.protocol, rnd.index)
    if mode not in modes:
        raise Conflict(
            f"{_label(rnd)} ({exp.protocol.value}) takes modes "
            f"{sorted(m.value for m in modes)}, not {mode.value}",
            round_id=round_id,
        )
    episode = Episode(
        round_id=round_id,
        station_id=station_id,
        operator_id=operator_id,
        mode=mode,
        status=EpisodeStatus.RECORDING,
        seed=seed,
        initial_config=initial_config or {},
        policy_checkpoint_id=policy_checkpoint_id,
    )
    session.add(episode)
    session.flush()
    return episode


def _charge(session: Session, rnd: Round, episode: Episode, frames: int) -> BudgetEntry | None:
    existing = session.execute(
        select(BudgetEntry).where(BudgetEntry.episode_id == episode.id)
    ).scalar_one_or_none()
    if existing is not None:
        return existing
    if frames <= 0:
        return None
    entry = BudgetEntry(round_id=rnd.id, episode_id=episode.id, frames=frames)
    session.add(entry)
    rnd.charged += frames
    session.flush()
    if rnd.status == RoundStatus.COLLECTING and rnd.charged >= rnd.budget:
        _closed(session, rnd)
    return entry


def finish_episode(
    session: Session,
    episode_id: int,
    *,
    outcome: Outcome,
    progress: int,
    length: int,
    human_frames: int,
    intervened: bool,
    status: EpisodeStatus = EpisodeStatus.COMPLETE,
    milestone: int | None = None,
    failure_reason: str | None = None,
) -> tuple[Episode, BudgetEntry | None]:
    """End a recording episode and charge its round per Algorithm 1, atomically and idempotently.

    ``milestone``: index of the furthest milestone the episode reached (-1: none; ``None``: not
    tracked, as on a real robot). ``failure_reason``: why it failed, as the station saw it (e.g. a
    controller fault with the SDK's message). Calling it again for an episode already finished with
    the same figures returns the existing ledger entry and charges nothing; different ones are a Conflict.
    """
    check_milestone(milestone)
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise NotFound(f"episode {episode_id} does not exist", episode_id=episode_id)
    rnd = _lock_round(session, episode.round_id)
    session.refresh(episode)
    if status not in (EpisodeStatus.COMPLETE, EpisodeStatus.INCOMPLETE, EpisodeStatus.ABORTED):
        raise InvalidInput(f"cannot finish an episode as {status.value}", status=status.value)
    accounting = episode_accounting(
        episode.mode,
        length=length,
        human_frames=human_frames,
        intervened=intervened,
        success=outcome == Outcome.SUCCESS,
    )
    if episode.status != EpisodeStatus.RECORDING:
        same = (episode.length, episode.human_frames, episode.outcome) == (length, human_frames, outcome)
        if not same:
            raise Conflict(
                f"episode {episode_id} is already {episode.status.value}", episode_id=episode_id
            )
        entry = session.execute(
            select(BudgetEntry).where(BudgetEntry.episode_id == episode_id)
        ).scalar_one_or_none()
        return episode, entry
    episode.status = status
    episode.outcome = outcome
    episode.progress = progress
    episode.milestone = milestone
    episode.failure_reason = failure_reason
    episode.length = length
    episode.human_frames = human_frames
    episode.intervened = intervened
    episode.ended_at = utcnow()
    entry = _charge(session, rnd, episode, accounting.charged)
    return episode, entry


def mark_incomplete(session: Session, episode_id: int, *, committed_frames: int) -> Episode:
    """After a crash: a ``recording`` episode becomes ``incomplete`` with its committed length.

    Nothing is charged here; a ledger row written before the crash is kept as it is.
    """
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise NotFound(f"episode {episode_id} does not exist", episode_id=episode_id)
    if episode.status != EpisodeStatus.RECORDING:
        return episode
    episode.status = EpisodeStatus.INCOMPLETE
    episode.length = committed_frames
    episode.ended_at = utcnow()
    session.flush()
    return episode


def recording_episode_ids(session: Session) -> list[int]:
    """Ids of episodes left in ``recording`` (after a crash these need recovery)."""
    return list(
        session.scalars(select(Episode.id).where(Episode.status == EpisodeStatus.RECORDING).order_by(Episode.id))
    )


def ledger_total(session: Session, round_id: int) -> int:
    """Sum of the ledger's frames for a round (equals ``Round.charged``)."""
    return int(
        session.scalar(select(func.coalesce(func.sum(BudgetEntry.frames), 0)).where(BudgetEntry.round_id == round_id))
        or 0
    )


def round_by_index(session: Session, experiment_id: int, index: int) -> Round:
    """Round ``index`` of an experiment, or NotFound."""
    rnd = session.execute(
        select(Round).where(Round.experiment_id == experiment_id, Round.index == index)
    ).scalar_one_or_none()
    if rnd is None:
        raise NotFound(f"experiment {experiment_id} has no round {index}", experiment_id=experiment_id, index=index)
    return rnd
