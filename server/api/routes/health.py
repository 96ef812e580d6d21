"""``GET /health``: is the service up and can it reach its database (no token needed)."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from storage.repositories.common import ping

router = APIRouter(prefix="/health", tags=["health"])

VERSION = "0.1.0"  # API version reported by /health


class Health(BaseModel):
    """Service status."""

    status: Literal["ok", "degraded"]
    database: str = Field(description="Database backend in use", examples=["sqlite"])
    version: str


@router.get("", response_model=Health, responses={503: {"model": Health, "description": "Database unreachable"}})
def health(request: Request) -> Health | JSONResponse:
    """Liveness and database reachability."""
    db = request.app.state.db
    backend = "sqlite" if db.is_sqlite else "postgresql"
    try:
        with db.session() as session:
            ping(session)
    except Exception:  # the database being down is what this route reports, not a server error
        body = Health(status="degraded", database=backend, version=VERSION)
        return JSONResponse(body.model_dump(), status_code=503)
    return Health(status="ok", database=backend, version=VERSION)
