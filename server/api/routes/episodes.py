"""Episodes: everyone reads and downloads frames; supervisors curate (exclude / include)."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from typing import IO, Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome
from server.api.deps import AnyUser, FilterId, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.episodes import EpisodeExclude, EpisodePublic
from storage.repositories import episodes as repo

router = APIRouter(prefix="/episodes", tags=["episodes"], responses=ERROR_RESPONSES)

EXPORT_SPOOL_BYTES = 32 * 2**20  # an export larger than this (bytes) is spooled to a temp file
EXPORT_READ_BYTES = 2**20  # bytes per streamed piece of an export


@router.get("", response_model=Page[EpisodePublic])
def list_episodes(
    session: SessionDep,
    _: AnyUser,
    page: PageDep,
    experiment_id: FilterId = None,
    round_id: FilterId = None,
    station_id: FilterId = None,
    operator_id: FilterId = None,
    mode: Annotated[EpisodeMode | None, Query()] = None,
    status: Annotated[EpisodeStatus | None, Query()] = None,
    outcome: Annotated[Outcome | None, Query()] = None,
    intervened: Annotated[bool | None, Query()] = None,
    excluded: Annotated[bool | None, Query(description="true: only excluded; false: only kept")] = None,
) -> Page[EpisodePublic]:
    """Episodes matching every given filter, by id."""
    result = repo.list_episodes(
        session,
        experiment_id=experiment_id,
        round_id=round_id,
        station_id=station_id,
        operator_id=operator_id,
        mode=mode,
        status=status,
        outcome=outcome,
        intervened=intervened,
        excluded=excluded,
        offset=page.offset,
        limit=page.limit,
    )
    return to_page(EpisodePublic, result)


@router.get("/{episode_id}", response_model=EpisodePublic)
def get_episode(episode_id: PathId, session: SessionDep, _: AnyUser) -> EpisodePublic:
    """One episode."""
    return EpisodePublic.model_validate(repo.get_episode(session, episode_id))


def _stream(fileobj: IO[bytes]) -> Iterator[bytes]:
    try:
        while piece := fileobj.read(EXPORT_READ_BYTES):
            yield piece
    finally:
        fileobj.close()


@router.get(
    "/{episode_id}/frames",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/zip": {}}, "description": "manifest.json, frames.parquet, cameras/"}},
)
def download_frames(episode_id: PathId, session: SessionDep, _: AnyUser, request: Request) -> StreamingResponse:
    """The episode's committed frames as a zip (404 if it has none yet)."""
    repo.get_episode(session, episode_id)
    spool = tempfile.SpooledTemporaryFile(max_size=EXPORT_SPOOL_BYTES)
    try:
        request.app.state.frames.write_export(episode_id, spool)
        size = spool.tell()
        spool.seek(0)
    except BaseException:
        spool.close()
        raise
    return StreamingResponse(
        _stream(spool),  # type: ignore[arg-type]
        media_type="application/zip",
        headers={
            "Content-Disposition": f'attachment; filename="episode_{episode_id}.zip"',
            "Content-Length": str(size),
        },
    )


@router.post("/{episode_id}/exclude", response_model=EpisodePublic)
def exclude_episode(episode_id: PathId, body: EpisodeExclude, session: SessionDep, _: Supervisor) -> EpisodePublic:
    """Leave the episode out of training, with a reason (409 if already excluded)."""
    return EpisodePublic.model_validate(repo.exclude_episode(session, episode_id, reason=body.reason))


@router.post("/{episode_id}/include", response_model=EpisodePublic)
def include_episode(episode_id: PathId, session: SessionDep, _: Supervisor) -> EpisodePublic:
    """Take an excluded episode back into training (409 if it is not excluded)."""
    return EpisodePublic.model_validate(repo.include_episode(session, episode_id))
