"""Tasks: everyone reads, supervisors create and change."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import AnyUser, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.tasks import TaskCreate, TaskPublic, TaskUpdate
from storage.repositories import tasks as repo

router = APIRouter(prefix="/tasks", tags=["tasks"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[TaskPublic])
def list_tasks(session: SessionDep, _: AnyUser, page: PageDep) -> Page[TaskPublic]:
    """All tasks."""
    return to_page(TaskPublic, repo.list_tasks(session, offset=page.offset, limit=page.limit))


@router.post("", response_model=TaskPublic, status_code=status.HTTP_201_CREATED)
def create_task(body: TaskCreate, session: SessionDep, _: Supervisor) -> TaskPublic:
    """Create a task with ordered, unique sub-task names (409 if the name is taken)."""
    task = repo.create_task(session, name=body.name, subtasks=body.subtasks, description=body.description)
    return TaskPublic.model_validate(task)


@router.get("/{task_id}", response_model=TaskPublic)
def get_task(task_id: PathId, session: SessionDep, _: AnyUser) -> TaskPublic:
    """One task."""
    return TaskPublic.model_validate(repo.get_task(session, task_id))


@router.patch("/{task_id}", response_model=TaskPublic)
def update_task(task_id: PathId, body: TaskUpdate, session: SessionDep, _: Supervisor) -> TaskPublic:
    """Rename or describe a task; its sub-tasks are fixed once an experiment uses it (409)."""
    task = repo.update_task(session, task_id, **body.model_dump(exclude_none=True))
    return TaskPublic.model_validate(task)
