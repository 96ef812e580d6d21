"""Segments: everyone reads; the operator assigned to the episode's station and supervisors label."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from rac_core.errors import PermissionDenied
from rac_core.vocabulary import LabeledBy, Role
from server.api.auth import Principal
from server.api.deps import AnyUser, PageDep, PathId, SessionDep
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.segments import SegmentCreate, SegmentPublic, SegmentUpdate
from storage.db import Session
from storage.repositories import episodes as episodes_repo
from storage.repositories import segments as repo
from storage.repositories.stations import is_station_operator

router = APIRouter(tags=["segments"], responses=ERROR_RESPONSES)


def _may_label(session: Session, principal: Principal, episode_id: int) -> None:
    """Supervisors label any episode; an operator only episodes of a station they are assigned to."""
    episode = episodes_repo.get_episode(session, episode_id)
    if principal.has_role(Role.SUPERVISOR):
        return
    if not is_station_operator(session, episode.station_id, principal.user_id):
        raise PermissionDenied(
            f"{principal.name} is not the operator of the station that recorded episode {episode_id}",
            episode_id=episode_id,
        )


@router.get("/episodes/{episode_id}/segments", response_model=Page[SegmentPublic])
def list_segments(
    episode_id: PathId,
    session: SessionDep,
    _: AnyUser,
    page: PageDep,
    labeled_by: Annotated[LabeledBy | None, Query()] = None,
) -> Page[SegmentPublic]:
    """The episode's segments in frame order (operator and automatic labels alike unless filtered)."""
    result = repo.list_segments(session, episode_id, labeled_by=labeled_by, offset=page.offset, limit=page.limit)
    return to_page(SegmentPublic, result)


@router.post("/episodes/{episode_id}/segments", response_model=SegmentPublic, status_code=status.HTTP_201_CREATED)
def create_segment(episode_id: PathId, body: SegmentCreate, session: SessionDep, principal: AnyUser) -> SegmentPublic:
    """Label frames of an episode (422 for a bad range, 409 if it overlaps a label of the same source)."""
    _may_label(session, principal, episode_id)
    segment = repo.create_segment(session, episode_id, **body.model_dump())
    return SegmentPublic.model_validate(segment)


@router.get("/segments/{segment_id}", response_model=SegmentPublic)
def get_segment(segment_id: PathId, session: SessionDep, _: AnyUser) -> SegmentPublic:
    """One segment."""
    return SegmentPublic.model_validate(repo.get_segment(session, segment_id))


@router.patch("/segments/{segment_id}", response_model=SegmentPublic)
def update_segment(
    segment_id: PathId, body: SegmentUpdate, session: SessionDep, principal: AnyUser
) -> SegmentPublic:
    """Relabel or move a segment, with the same checks as creating one."""
    segment = repo.get_segment(session, segment_id)
    _may_label(session, principal, segment.episode_id)
    segment = repo.update_segment(session, segment_id, **body.model_dump(exclude_none=True))
    return SegmentPublic.model_validate(segment)


@router.delete("/segments/{segment_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_segment(segment_id: PathId, session: SessionDep, principal: AnyUser) -> None:
    """Remove a segment label."""
    segment = repo.get_segment(session, segment_id)
    _may_label(session, principal, segment.episode_id)
    repo.delete_segment(session, segment_id)
