"""Stations: where episodes are recorded, each with at most one assigned operator."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.text import check_name
from storage.models import Station
from storage.repositories.common import Page, flush, paginate
from storage.repositories.users import get_user

BACKENDS = ("sim", "robot")  # the kinds of backend a station can drive


def create_station(session: Session, *, name: str, backend: str = "sim") -> Station:
    """Create a station. Conflict if the name is taken, InvalidInput if it is no name (rac_core.text)."""
    check_name(name)
    if backend not in BACKENDS:
        raise InvalidInput(f"backend must be one of {list(BACKENDS)}, got {backend!r}", field="backend")
    other = session.scalar(select(Station.id).where(Station.name == name))
    if other is not None:
        raise Conflict(f"a station named {name!r} already exists (id {other})", station_id=other)
    station = Station(name=name, backend=backend)
    session.add(station)
    flush(session, f"station {name!r}")
    return station


def get_station(session: Session, station_id: int) -> Station:
    """The station with this id, or NotFound."""
    station = session.get(Station, station_id)
    if station is None:
        raise NotFound(f"station {station_id} does not exist", station_id=station_id)
    return station


def get_station_by_name(session: Session, name: str) -> Station:
    """The station named ``name``, or NotFound."""
    station = session.scalar(select(Station).where(Station.name == name))
    if station is None:
        raise NotFound(f"no station is named {name!r}", name=name)
    return station


def list_stations(session: Session, *, offset: int = 0, limit: int = 50) -> Page[Station]:
    """Stations by id."""
    return paginate(session, select(Station).order_by(Station.id), offset=offset, limit=limit)


def assign_operator(session: Session, station_id: int, user_id: int | None) -> Station:
    """Assign an active user as the station's operator, or unassign with None."""
    station = get_station(session, station_id)
    if user_id is not None:
        user = get_user(session, user_id)
        if not user.is_active:
            raise Conflict(f"user {user_id} is deactivated and cannot operate a station", user_id=user_id)
    station.operator_id = user_id
    flush(session, f"station {station_id}")
    return station


def is_station_operator(session: Session, station_id: int | None, user_id: int | None) -> bool:
    """True when ``user_id`` is the operator assigned to ``station_id``."""
    if station_id is None or user_id is None:
        return False
    station = session.get(Station, station_id)
    return station is not None and station.operator_id == user_id
