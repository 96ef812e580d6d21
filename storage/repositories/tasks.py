"""Tasks: named long-horizon tasks with ordered sub-tasks."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.text import check_name, trim
from storage.models import Experiment, Task
from storage.repositories.common import Page, flush, paginate


def _check_subtasks(subtasks: Sequence[str]) -> list[str]:
    if not subtasks:
        raise InvalidInput("subtasks must name at least one sub-task", field="subtasks")
    for i, s in enumerate(subtasks):
        check_name(s, f"subtasks[{i}]")
    names = [trim(s) for s in subtasks]
    if len(set(names)) != len(names):
        raise InvalidInput(f"subtasks: names must be unique, got {names}", field="subtasks")
    return names


def _check_name_free(session: Session, name: str, *, except_id: int | None = None) -> None:
    """InvalidInput when ``name`` is no name (rac_core.text), Conflict when another task has it."""
    check_name(name)
    other = session.scalar(select(Task.id).where(Task.name == name))
    if other is not None and other != except_id:
        raise Conflict(f"a task named {name!r} already exists (id {other})", task_id=other)


def create_task(session: Session, *, name: str, subtasks: Sequence[str], description: str = "") -> Task:
    """Create a task. Conflict if the name is taken, InvalidInput for a name or sub-task that is no
    name (rac_core.text: blank, or holding a control or format character) or repeated sub-tasks."""
    names = _check_subtasks(subtasks)
    _check_name_free(session, name)
    task = Task(name=name, subtasks=names, description=description)
    session.add(task)
    flush(session, f"task {name!r}")
    return task


def get_task(session: Session, task_id: int) -> Task:
    """The task with this id, or NotFound."""
    task = session.get(Task, task_id)
    if task is None:
        raise NotFound(f"task {task_id} does not exist", task_id=task_id)
    return task


def list_tasks(session: Session, *, offset: int = 0, limit: int = 50) -> Page[Task]:
    """Tasks by id."""
    return paginate(session, select(Task).order_by(Task.id), offset=offset, limit=limit)


def update_task(
    session: Session,
    task_id: int,
    *,
    name: str | None = None,
    description: str | None = None,
    subtasks: Sequence[str] | None = None,
) -> Task:
    """Rename, describe or re-list sub-tasks. Sub-tasks are fixed once an experiment uses the task."""
    task = get_task(session, task_id)
    if name is not None and name != task.name:
        _check_name_free(session, name, except_id=task_id)
        task.name = name
    if description is not None:
        task.description = description
    if subtasks is not None:
        names = _check_subtasks(subtasks)
        if names != list(task.subtasks):
            used = session.scalar(select(Experiment.id).where(Experiment.task_id == task_id).limit(1))
            if used is not None:
                raise Conflict(
                    f"task {task_id} is used by experiment {used}: its sub-tasks can no longer change",
                    task_id=task_id,
                )
            task.subtasks = names
    flush(session, f"task {task_id}")
    return task
