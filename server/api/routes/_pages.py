"""Turning a repository page into a response page."""

from __future__ import annotations

from typing import Any, TypeVar

from pydantic import BaseModel

from server.api.schemas.common import Page
from storage.repositories.common import Page as RepoPage

S = TypeVar("S", bound=BaseModel)


def to_page(schema: type[S], page: RepoPage[Any]) -> Page[S]:
    """A response page of ``schema`` items from a repository page of ORM rows."""
    return Page[schema](  # type: ignore[valid-type]
        items=[schema.model_validate(item) for item in page.items],
        total=page.total,
        offset=page.offset,
        limit=page.limit,
    )
