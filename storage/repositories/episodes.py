"""Episodes: listing with filters and curation (leaving an episode out of training).

Starting and finishing episodes charges the budget and lives in ``budget.py``.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome
from storage.models import Episode, Round
from storage.repositories.common import Page, flush, paginate


def get_episode(session: Session, episode_id: int) -> Episode:
    """The episode with this id, or NotFound."""
    episode = session.get(Episode, episode_id)
    if episode is None:
        raise NotFound(f"episode {episode_id} does not exist", episode_id=episode_id)
    return episode


def list_episodes(
    session: Session,
    *,
    experiment_id: int | None = None,
    round_id: int | None = None,
    station_id: int | None = None,
    operator_id: int | None = None,
    mode: EpisodeMode | None = None,
    status: EpisodeStatus | None = None,
    outcome: Outcome | None = None,
    intervened: bool | None = None,
    excluded: bool | None = None,
    offset: int = 0,
    limit: int = 50,
) -> Page[Episode]:
    """Episodes by id, filtered by any combination of the arguments."""
    stmt = select(Episode).order_by(Episode.id)
    if experiment_id is not None:
        stmt = stmt.join(Round, Round.id == Episode.round_id).where(Round.experiment_id == experiment_id)
    if round_id is not None:
        stmt = stmt.where(Episode.round_id == round_id)
    if station_id is not None:
        stmt = stmt.where(Episode.station_id == station_id)
    if operator_id is not None:
        stmt = stmt.where(Episode.operator_id == operator_id)
    if mode is not None:
        stmt = stmt.where(Episode.mode == mode)
    if status is not None:
        stmt = stmt.where(Episode.status == status)
    if outcome is not None:
        stmt = stmt.where(Episode.outcome == outcome)
    if intervened is not None:
        stmt = stmt.where(Episode.intervened.is_(intervened))
    if excluded is not None:
        stmt = stmt.where(Episode.excluded.is_(excluded))
    return paginate(session, stmt, offset=offset, limit=limit)


def exclude_episode(session: Session, episode_id: int, *, reason: str) -> Episode:
    """Leave an episode out of training, saying why. Conflict if it is already excluded."""
    if not reason.strip():
        raise InvalidInput("reason must say why the episode is excluded", field="reason")
    episode = get_episode(session, episode_id)
    if episode.excluded:
        raise Conflict(
            f"episode {episode_id} is already excluded ({episode.exclude_reason})", episode_id=episode_id
        )
    episode.excluded = True
    episode.exclude_reason = reason.strip()
    flush(session, f"episode {episode_id}")
    return episode


def include_episode(session: Session, episode_id: int) -> Episode:
    """Take an excluded episode back into training. Conflict if it is not excluded."""
    episode = get_episode(session, episode_id)
    if not episode.excluded:
        raise Conflict(f"episode {episode_id} is not excluded", episode_id=episode_id)
    episode.excluded = False
    episode.exclude_reason = None
    flush(session, f"episode {episode_id}")
    return episode
