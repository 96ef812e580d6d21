"""Training jobs: everyone reads; supervisors enqueue and cancel queued ones."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from rac_core.vocabulary import JobStatus
from server.api.deps import AnyUser, FilterId, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.jobs import JobCreate, JobPublic
from storage.repositories import jobs as repo

router = APIRouter(prefix="/training-jobs", tags=["training jobs"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[JobPublic])
def list_jobs(
    session: SessionDep,
    _: AnyUser,
    page: PageDep,
    experiment_id: FilterId = None,
    status: Annotated[JobStatus | None, Query()] = None,
) -> Page[JobPublic]:
    """Training jobs, optionally of one experiment or status."""
    result = repo.list_jobs(session, experiment_id=experiment_id, status=status, offset=page.offset, limit=page.limit)
    return to_page(JobPublic, result)


@router.post("", response_model=JobPublic, status_code=status.HTTP_201_CREATED)
def enqueue_job(body: JobCreate, session: SessionDep, _: Supervisor) -> JobPublic:
    """Queue a training run; a worker (`rac worker`) claims it."""
    return JobPublic.model_validate(repo.enqueue_job(session, **body.model_dump()))


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job_id: PathId, session: SessionDep, _: AnyUser) -> JobPublic:
    """One training job with its progress."""
    return JobPublic.model_validate(repo.get_job(session, job_id))


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job_id: PathId, session: SessionDep, principal: Supervisor) -> JobPublic:
    """Cancel a queued job (409 once a worker has claimed it or it has ended)."""
    return JobPublic.model_validate(repo.cancel_job(session, job_id, by=principal.name))
