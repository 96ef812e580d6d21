"""Users: admins manage them; anyone may ask who they are (``/users/me``).

A user's own path is ``/users/{user_id:int}``: only digits match it, so ``/users/me`` is never
read as an id (``PATCH /users/me`` is a 405 naming GET, not a 422 about ``user_id``). The id
then goes through the same bounded type as every other path id.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from rac_core.vocabulary import Role
from server.api.deps import Admin, AnyUser, PageDep, PathId, SessionDep
from server.api.errors import ERROR_RESPONSES, ErrorBody
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.users import Me, UserCreate, UserPublic, UserUpdate
from storage.repositories import users as repo

router = APIRouter(prefix="/users", tags=["users"], responses=ERROR_RESPONSES)


@router.get("/me", response_model=Me)
def me(principal: AnyUser) -> Me:
    """The caller's identity and role."""
    return Me(user_id=principal.user_id, name=principal.name, role=principal.role)


@router.get("", response_model=Page[UserPublic])
def list_users(
    session: SessionDep, _: Admin, page: PageDep, role: Annotated[Role | None, Query()] = None
) -> Page[UserPublic]:
    """All users, optionally of one role."""
    return to_page(UserPublic, repo.list_users(session, role=role, offset=page.offset, limit=page.limit))


@router.post("", response_model=UserPublic, status_code=status.HTTP_201_CREATED)
def create_user(body: UserCreate, session: SessionDep, _: Admin) -> UserPublic:
    """Create a user (409 if the name is taken); give them a token with POST /users/{id}/tokens."""
    return UserPublic.model_validate(repo.create_user(session, name=body.name, role=body.role))


@router.get("/{user_id:int}", response_model=UserPublic)
def get_user(user_id: PathId, session: SessionDep, _: Admin) -> UserPublic:
    """One user."""
    return UserPublic.model_validate(repo.get_user(session, user_id))


@router.patch(
    "/{user_id:int}",
    response_model=UserPublic,
    responses={409: {"model": ErrorBody, "description": "An admin's own account cannot be deactivated or demoted "
                     "by themselves, nor the last active admin's by anyone; nothing changed"}},
)
def update_user(user_id: PathId, body: UserUpdate, session: SessionDep, principal: Admin) -> UserPublic:
    """Change a user's role or deactivate them (their tokens stop working). 409 for an admin
    deactivating or demoting themselves, or the last active admin."""
    changes = body.model_dump(exclude_none=True)
    return UserPublic.model_validate(repo.update_user(session, user_id, actor_id=principal.user_id, **changes))
