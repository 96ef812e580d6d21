"""Segments: labelled runs of frames ``[first_frame, last_frame]`` (inclusive) of one episode.

Labels from the operator and from the automatic labeller are both kept; segments with the
same ``labeled_by`` may not overlap within an episode.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import EpisodeStatus, LabeledBy, SegmentKind
from storage.models import Episode, Segment
from storage.repositories.common import Page, flush, paginate
from storage.repositories.episodes import get_episode


def _check_range(
    session: Session,
    episode: Episode,
    *,
    first_frame: int,
    last_frame: int,
    labeled_by: LabeledBy,
    except_id: int | None = None,
) -> None:
    if first_frame < 0:
        raise InvalidInput(f"first_frame must be >= 0, got {first_frame}", field="first_frame")
    if last_frame < first_frame:
        raise InvalidInput(
            f"last_frame ({last_frame}) must be >= first_frame ({first_frame})", field="last_frame"
        )
    if episode.status != EpisodeStatus.RECORDING and last_frame >= episode.length:
        raise InvalidInput(
            f"last_frame {last_frame} is past the end of episode {episode.id} ({episode.length} frames)",
            field="last_frame",
        )
    stmt = select(Segment).where(
        Segment.episode_id == episode.id,
        Segment.labeled_by == labeled_by,
        Segment.first_frame <= last_frame,
        Segment.last_frame >= first_frame,
    )
    if except_id is not None:
        stmt = stmt.where(Segment.id != except_id)
    clash = session.scalars(stmt.limit(1)).first()
    if clash is not None:
        raise Conflict(
            f"frames {first_frame}..{last_frame} overlap {labeled_by.value} segment {clash.id} "
            f"({clash.first_frame}..{clash.last_frame})",
            segment_id=clash.id,
        )


def create_segment(
    session: Session,
    episode_id: int,
    *,
    kind: SegmentKind,
    first_frame: int,
    last_frame: int,
    labeled_by: LabeledBy = LabeledBy.OPERATOR,
    score: float | None = None,
) -> Segment:
    """Label frames of an episode. InvalidInput for a bad range, Conflict for an overlap."""
    episode = get_episode(session, episode_id)
    labeled_by = LabeledBy(labeled_by)
    _check_range(session, episode, first_frame=first_frame, last_frame=last_frame, labeled_by=labeled_by)
    segment = Segment(
        episode_id=episode_id,
        kind=SegmentKind(kind),
        first_frame=first_frame,
        last_frame=last_frame,
        labeled_by=labeled_by,
        score=score,
    )
    session.add(segment)
    flush(session, f"segment of episode {episode_id}")
    return segment


def get_segment(session: Session, segment_id: int) -> Segment:
    """The segment with this id, or NotFound."""
    segment = session.get(Segment, segment_id)
    if segment is None:
        raise NotFound(f"segment {segment_id} does not exist", segment_id=segment_id)
    return segment


def list_segments(
    session: Session,
    episode_id: int,
    *,
    labeled_by: LabeledBy | None = None,
    offset: int = 0,
    limit: int = 50,
) -> Page[Segment]:
    """An episode's segments in frame order. NotFound for an unknown episode."""
    get_episode(session, episode_id)
    stmt = select(Segment).where(Segment.episode_id == episode_id)
    if labeled_by is not None:
        stmt = stmt.where(Segment.labeled_by == labeled_by)
    stmt = stmt.order_by(Segment.first_frame, Segment.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def update_segment(
    session: Session,
    segment_id: int,
    *,
    kind: SegmentKind | None = None,
    first_frame: int | None = None,
    last_frame: int | None = None,
    score: float | None = None,
) -> Segment:
    """Relabel or move a segment, with the same checks as creating one."""
    segment = get_segment(session, segment_id)
    episode = get_episode(session, segment.episode_id)
    first = segment.first_frame if first_frame is None else first_frame
    last = segment.last_frame if last_frame is None else last_frame
    _check_range(
        session, episode, first_frame=first, last_frame=last, labeled_by=segment.labeled_by, except_id=segment_id
    )
    segment.first_frame, segment.last_frame = first, last
    if kind is not None:
        segment.kind = SegmentKind(kind)
    if score is not None:
        segment.score = score
    flush(session, f"segment {segment_id}")
    return segment


def delete_segment(session: Session, segment_id: int) -> None:
    """Remove a segment label."""
    segment = get_segment(session, segment_id)
    session.delete(segment)
    flush(session, f"segment {segment_id}")


def human_frames_by_kind(session: Session, round_id: int) -> dict[str, int]:
    """Frames and count of the human segments of a round's complete episodes:
    ``{"recovery": frames, "correction": frames, "interventions": corrections}``.

    Per episode the operator's labels count where there are any, else the labeller's (as in a
    dataset snapshot); every intervention has exactly one correction segment.
    """
    rows = session.execute(
        select(Segment).join(Episode, Segment.episode_id == Episode.id)
        .where(Episode.round_id == round_id, Episode.status == EpisodeStatus.COMPLETE,
               Segment.kind.in_((SegmentKind.RECOVERY, SegmentKind.CORRECTION)))
        .order_by(Segment.episode_id, Segment.first_frame)
    ).scalars().all()
    by_episode: dict[int, list[Segment]] = {}
    for seg in rows:
        by_episode.setdefault(seg.episode_id, []).append(seg)
    out = {"recovery": 0, "correction": 0, "interventions": 0}
    for segs in by_episode.values():
        chosen = [s for s in segs if s.labeled_by == LabeledBy.OPERATOR] or segs
        for seg in chosen:
            out[seg.kind.value] += seg.last_frame - seg.first_frame + 1
            out["interventions"] += seg.kind == SegmentKind.CORRECTION
    return out
