"""Stations: everyone reads; supervisors create them and assign operators."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.api.deps import AnyUser, PageDep, PathId, SessionDep, Supervisor
from server.api.errors import ERROR_RESPONSES
from server.api.routes._pages import to_page
from server.api.schemas.common import Page
from server.api.schemas.stations import StationAssign, StationCreate, StationPublic
from storage.repositories import stations as repo

router = APIRouter(prefix="/stations", tags=["stations"], responses=ERROR_RESPONSES)


@router.get("", response_model=Page[StationPublic])
def list_stations(session: SessionDep, _: AnyUser, page: PageDep) -> Page[StationPublic]:
    """All stations."""
    return to_page(StationPublic, repo.list_stations(session, offset=page.offset, limit=page.limit))


@router.post("", response_model=StationPublic, status_code=status.HTTP_201_CREATED)
def create_station(body: StationCreate, session: SessionDep, _: Supervisor) -> StationPublic:
    """Create a station (409 if the name is taken)."""
    return StationPublic.model_validate(repo.create_station(session, name=body.name, backend=body.backend))


@router.get("/{station_id}", response_model=StationPublic)
def get_station(station_id: PathId, session: SessionDep, _: AnyUser) -> StationPublic:
    """One station."""
    return StationPublic.model_validate(repo.get_station(session, station_id))


@router.put("/{station_id}/operator", response_model=StationPublic)
def assign_operator(station_id: PathId, body: StationAssign, session: SessionDep, _: Supervisor) -> StationPublic:
    """Assign the station's operator, or unassign with ``user_id: null``."""
    return StationPublic.model_validate(repo.assign_operator(session, station_id, body.user_id))
