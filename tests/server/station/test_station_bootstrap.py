"""``server.station.bootstrap.station_row``: the station row ``rac serve`` drives, found by its name."""

from __future__ import annotations

from server.station.bootstrap import SIM_STATION_NAME, station_row
from storage.repositories import stations


def test_a_restart_drives_the_same_row_however_many_stations_come_before_it(db):
    with db.session() as session:
        for i in range(501):  # more than one page of the station list
            stations.create_station(session, name=f"bench-{i}")
    first = station_row(db, SIM_STATION_NAME, "sim")
    assert station_row(db, SIM_STATION_NAME, "sim") == first  # the next `rac serve` reuses it
    with db.session() as session:
        station = stations.get_station(session, first)
        assert (station.name, station.backend) == (SIM_STATION_NAME, "sim")
        assert stations.list_stations(session, offset=0, limit=1).total == 502
