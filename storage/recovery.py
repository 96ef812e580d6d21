"""Crash recovery: episodes left ``recording`` become ``incomplete`` with their committed frames.

Run at start-up and by ``rac db recover``. For each episode the database still shows as
recording, the frame store's leftovers (temp files, chunks no manifest names) are removed
under the episode's lock, and the episode is marked ``incomplete`` with its committed
frame count as its length. The budget ledger is not touched: an episode charged before
the crash keeps its one entry, and recovery never charges. Episodes whose writer is still
alive (its lock is held, e.g. another station on the same frame store) are left alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from storage.db import Database
from storage.framestore import FrameStore, WriterAlive
from storage.repositories.budget import mark_incomplete, recording_episode_ids


@dataclass(frozen=True)
class RecoveredEpisode:
    """What recovery did to one episode that was left ``recording``."""

    episode_id: int
    committed_frames: int  # frames kept; the episode's length from now on
    dropped_files: tuple[str, ...]  # uncommitted leftovers removed from its folder
    marked_incomplete: bool  # False when a live writer still holds it (left recording)


def recover(
    db: Database,
    store: FrameStore,
    *,
    on_progress: Callable[[int, int], None] | None = None,
) -> list[RecoveredEpisode]:
    """Mark every episode left ``recording`` as ``incomplete``; returns one entry per such episode.

    ``on_progress(done, total)`` is called after each episode (for progress bars).
    """
    with db.session() as session:
        episode_ids = recording_episode_ids(session)
    results: list[RecoveredEpisode] = []
    for done, episode_id in enumerate(episode_ids, start=1):
        try:
            # Hold the episode's lock across the DB update so no writer can reopen it in between.
            with store.recovery_lock(episode_id) as (committed, dropped):
                with db.session() as session:
                    mark_incomplete(session, episode_id, committed_frames=committed)
                results.append(RecoveredEpisode(episode_id, committed, tuple(dropped), True))
        except WriterAlive:
            results.append(
                RecoveredEpisode(episode_id, store.committed_frames(episode_id), (), False)
            )
        if on_progress is not None:
            on_progress(done, len(episode_ids))
    return results
