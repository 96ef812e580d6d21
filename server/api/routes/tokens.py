"""API tokens: admins create, list and revoke them. The secret is returned once, at creation."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, status

from server.api.auth import hash_token, new_token
from server.api.deps import Admin, PageDep, PathId, SessionDep
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.users import TokenCreate, TokenCreated, TokenPublic
from storage.repositories import users as repo

router = APIRouter(tags=["tokens"], responses=ERROR_RESPONSES)


@router.post("/users/{user_id}/tokens", response_model=TokenCreated, status_code=status.HTTP_201_CREATED)
def create_token(
    user_id: PathId, session: SessionDep, _: Admin, body: Annotated[TokenCreate | None, Body()] = None
) -> TokenCreated:
    """Create a bearer token for a user; the response holds the token, shown only this once."""
    token = new_token()
    row = repo.create_token(session, user_id, token_hash=hash_token(token), name=body.name if body else "")
    return TokenCreated.model_validate({**TokenPublic.model_validate(row).model_dump(), "token": token})


@router.get("/users/{user_id}/tokens", response_model=Page[TokenPublic])
def list_tokens(user_id: PathId, session: SessionDep, _: Admin, page: PageDep) -> Page[TokenPublic]:
    """A user's tokens (metadata only)."""
    return to_page(TokenPublic, repo.list_tokens(session, user_id, offset=page.offset, limit=page.limit))


@router.post("/tokens/{token_id}/revoke", response_model=TokenPublic)
def revoke_token(token_id: PathId, session: SessionDep, _: Admin) -> TokenPublic:
    """Revoke a token (409 if it was already revoked)."""
    return TokenPublic.model_validate(repo.revoke_token(session, token_id))
