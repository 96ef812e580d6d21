"""``server.station.bootstrap``: the station row ``rac serve`` drives, found by its name, and the
policy each of its episodes deploys."""

from __future__ import annotations

import pytest

from rac_core.errors import NotFound
from rac_core.vocabulary import Protocol
from server.station.bootstrap import SIM_STATION_NAME, CheckpointPolicies, station_row
from server.station.checkpoint_policy import CheckpointPolicy
from storage.repositories import checkpoints, experiments, stations, tasks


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


def _experiment_with_checkpoint(db, path: str) -> tuple[int, int]:
    with db.session() as session:
        task_id = tasks.create_task(session, name="t", subtasks=["reach"]).id
        experiment_id = experiments.create_experiment(session, name="e", task_id=task_id, protocol=Protocol.RAC,
                                                      round_budget=100, num_rounds=1).id
        return experiment_id, checkpoints.create_checkpoint(session, experiment_id=experiment_id, path=path).id


# POST /checkpoints takes any path of up to 4096 characters; schemathesis registered "0" * 4096,
# and the next POST /stations/1/episodes of that experiment was a 500 (OSError: File name too long)
@pytest.mark.parametrize("path", ["0" * 4096, "x" * 256 + ".pt"], ids=["past-PATH_MAX", "name-past-255-bytes"])
def test_a_checkpoint_path_the_os_cannot_look_up_is_not_found_not_an_os_error(sqlite_db, tmp_path, path):
    experiment_id, checkpoint_id = _experiment_with_checkpoint(sqlite_db, path)
    (tmp_path / "artifacts").mkdir()
    fallback_used = []
    policies = CheckpointPolicies(sqlite_db, tmp_path / "artifacts", fallback=lambda: fallback_used.append(1))
    with pytest.raises(NotFound) as refused:  # the API's 404, with the reason
        policies(experiment_id)
    assert refused.value.message == f"checkpoint {checkpoint_id}: its file cannot be opened (File name too long)"
    assert not fallback_used  # the episode does not start on another policy than the registered one
    with pytest.raises(NotFound) as refused:  # rac collect --checkpoint ID
        CheckpointPolicy.load(sqlite_db, tmp_path / "artifacts", checkpoint_id)
    assert "File name too long" in refused.value.message
