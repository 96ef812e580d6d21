"""LeRobot import: what it refuses (a corrupt file, another state size, an unmapped camera, another
frame rate), in one line naming what is wrong, changing nothing; what a round trip keeps."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from server.interop.lerobot_export import LeRobotExporter
from server.interop.lerobot_import import DatasetMismatch, LeRobotImporter
from server.station.collect import CollectPlan, run_collection
from storage.models import Episode
from storage.repositories import budget
from tests.server.interop.test_lerobot import HZ, _experiment, recorded  # noqa: F401  (the fixture)

INFO = "meta/info.json"
DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
VIDEO = "videos/observation.images.overhead/chunk-000/file-000.mp4"


def _export(rec, name: str, **kw) -> Path:
    out = rec["tmp"] / name
    LeRobotExporter(rec["db"], rec["store"], control_hz=HZ).export(rec["experiment"], out, rounds=(0, 0), **kw)
    return out


def _target(rec, name: str) -> int:
    exp = _experiment(rec["db"], name)
    with rec["db"].session() as s:
        budget.open_round(s, exp)
    return exp


def _round0(rec, experiment_id: int) -> list[Episode]:
    with rec["db"].session() as s:
        rnd = budget.round_by_index(s, experiment_id, 0)
        rows = s.query(Episode).filter_by(round_id=rnd.id).order_by(Episode.id).all()
        s.expunge_all()
        return rows


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def _edit_info(root: Path, change) -> None:
    info = json.loads((root / INFO).read_text())
    (root / INFO).write_text(json.dumps(change(info)))


def _rewrite(path: Path, change) -> None:
    pq.write_table(change(pq.read_table(path)), path)


def _narrow_state(table: pa.Table) -> pa.Table:
    rows = [v[:39] for v in table.column("observation.state").to_pylist()]
    i = table.column_names.index("observation.state")
    return table.set_column(i, "observation.state", pa.array(rows, pa.list_(pa.float32())))


CORRUPT = {
    "truncated info.json": (INFO, lambda root: _truncate(root / INFO), "is not valid JSON"),
    "info.json holds a list": (INFO, lambda root: _edit_info(root, lambda i: [i]), "holds a JSON list, not the object"),
    "features is not an object": (INFO, lambda root: _edit_info(root, lambda i: {**i, "features": "state"}),
                                  "'features' must be an object of feature objects"),
    "fps is missing": (INFO, lambda root: _edit_info(root, lambda i: {k: v for k, v in i.items() if k != "fps"}),
                       "'fps' must be a positive number"),
    "truncated data parquet": (DATA, lambda root: _truncate(root / DATA), "is not a readable parquet file"),
    "data lacks the action column": (DATA, lambda root: _rewrite(root / DATA, lambda t: t.drop_columns(["action"])),
                                     "lacks column 'action'"),
    "state rows narrower than info.json says": (DATA, lambda root: _rewrite(root / DATA, _narrow_state),
                                                "column 'observation.state' has rows of 39 values"),
    "garbage episodes parquet": (EPISODES, lambda root: (root / EPISODES).write_bytes(b"PAR1 not really" * 40),
                                 "is not a readable parquet file"),
    "episodes lack their length": (EPISODES, lambda root: _rewrite(root / EPISODES, lambda t: t.drop_columns(["length"])),
                                   "lacks column 'length'"),
    "truncated mp4": (VIDEO, lambda root: _truncate(root / VIDEO, 0.3), "overhead"),
}


@pytest.mark.parametrize("case", sorted(CORRUPT))
def test_a_corrupt_dataset_gets_one_line_naming_the_file_and_imports_nothing(recorded, rac_cli, case):  # noqa: F811
    file, corrupt, what = CORRUPT[case]
    root = _export(recorded, "dataset")
    corrupt(root)
    target = _target(recorded, "target")
    frames_before = sorted(p.name for p in (recorded["tmp"] / "data" / "frames").iterdir())
    result = rac_cli(["import", "lerobot", "--dir", root, "--experiment", target, "--round", 0])
    assert result.exit_code == 1, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in result.output, result.output
    assert str(root / file) in errors[0] and what in errors[0] and errors[0].endswith("(nothing was imported)"), errors
    assert _round0(recorded, target) == []
    assert sorted(p.name for p in (recorded["tmp"] / "data" / "frames").iterdir()) == frames_before


def _sim_demos(rec, name: str, *, episodes: int = 2, seconds: float = 1.0, seed: int = 5) -> int:
    """An experiment whose round 0 holds scripted sim demos (39-D state) that timed out."""
    exp = _target(rec, name)
    run_collection(rec["db"], rec["store"], CollectPlan(experiment_id=exp, round_index=0, episodes=episodes,
                                                        seed=seed, max_episode_s=seconds))
    return exp


def test_the_round_trip_keeps_outcome_milestone_seed_and_wall_times(recorded):  # noqa: F811
    db, store = recorded["db"], recorded["store"]
    source = _sim_demos(recorded, "timed-out", seconds=5.0)  # long enough to pass milestones, too short to finish
    out = recorded["tmp"] / "timed-out"
    LeRobotExporter(db, store, control_hz=HZ).export(source, out, all_frames=True)
    rows = pq.read_table(out / DATA).to_pydict()
    meta = pq.read_table(out / EPISODES).to_pylist()
    originals = _round0(recorded, source)
    # rac.t_wall counts seconds from the episode's first tick; the origin is in the episode's row
    first = store.reader(originals[0].id)
    assert meta[0]["rac/t_wall_origin"] == first.frame(0).t_wall
    walls = np.asarray([t for e, t in zip(rows["episode_index"], rows["rac.t_wall"]) if e == 0])
    assert walls[0] == 0.0 and len(np.unique(walls.astype(np.float32))) == len(walls)  # distinct as float32

    target = _experiment(db, "back")
    with db.session() as s:
        budget.open_round(s, target)
    LeRobotImporter(db, store, control_hz=HZ).import_dataset(out, target)
    back = _round0(recorded, target)
    assert [e.outcome for e in originals] == [e.outcome for e in back] == ["failure", "failure"]  # timed out
    assert all(e.milestone is not None and e.milestone >= 1 for e in originals)  # a milestone to lose
    assert [(e.seed, e.progress, e.milestone, e.failure_reason) for e in back] == [
        (e.seed, e.progress, e.milestone, e.failure_reason) for e in originals]
    assert [e.seed for e in back] == [5, 6]
    assert [e.initial_config["source_episode_id"] for e in back] == [e.id for e in originals]
    for old, new in zip(originals, back):
        a, b = store.reader(old.id), store.reader(new.id)
        assert np.array_equal(a.column("t_wall"), b.column("t_wall"))  # exactly the recorded wall times


def test_a_dataset_of_another_state_size_than_the_rounds_demos_is_refused(recorded):  # noqa: F811
    db, store = recorded["db"], recorded["store"]
    target = _sim_demos(recorded, "sim-39d", episodes=1)  # round 0 already holds 39-D demos
    before = _round0(recorded, target)
    with db.session() as s:
        charged = budget.round_by_index(s, target, 0).charged
    root = _export(recorded, "forty-d")  # the recorded demos' 40-D state
    with pytest.raises(DatasetMismatch) as refused:
        LeRobotImporter(db, store, control_hz=HZ).import_dataset(root, target)
    message = refused.value.message
    assert "'observation.state' (state) is 40-D but round 0" in message and "39-D demos" in message
    assert "\n" not in message
    assert [e.id for e in _round0(recorded, target)] == [e.id for e in before]
    with db.session() as s:
        assert budget.round_by_index(s, target, 0).charged == charged


def test_a_later_round_is_refused_a_state_size_its_training_data_does_not_have(recorded):  # noqa: F811
    """Round 1 of batched demos trains on D_0..1, and an arm's rounds on the round 0 it shares: 40-D
    demos imported into round 1 over 39-D demos in round 0 are refused at import, not by the
    worker's numpy error when it trains the round."""
    from rac_core.vocabulary import Protocol
    from storage.repositories import experiments
    from storage.repositories.snapshots import ROUND0_FROM

    db, store = recorded["db"], recorded["store"]
    with db.session() as s:
        task_id = experiments.get_experiment(s, recorded["experiment"]).task_id
        made: dict[str, int] = {}
        for name in ("batched", "arm"):
            made[name] = experiments.create_experiment(
                s, name=name, task_id=task_id, protocol=Protocol.BATCHED_DEMOS, round_budget=100_000, num_rounds=2,
                config={ROUND0_FROM: made["batched"]} if name == "arm" else {}).id
        source = made["batched"]
        budget.open_round(s, source)
    run_collection(db, store, CollectPlan(experiment_id=source, round_index=0, episodes=1, max_episode_s=1.0))
    with db.session() as s:
        budget.open_round(s, made["arm"])  # the arm's round 0 holds nothing: its D_0 is the source's
        for exp in made.values():  # round 0 closed, round 1 collecting
            budget.close_round(s, budget.round_by_index(s, exp, 0).id)
            budget.open_round(s, exp)
        round0 = budget.round_by_index(s, source, 0).id
    root = _export(recorded, "forty-d")  # the recorded demos' 40-D state
    importer = LeRobotImporter(db, store, control_hz=HZ)
    for name, exp in made.items():
        with pytest.raises(DatasetMismatch) as refused:
            importer.import_dataset(root, exp, round_index=1)
        message = refused.value.message
        assert f"is 40-D but round 0 (id {round0}) of experiment {source} already holds 39-D demos" in message, (
            name, message)
        with db.session() as s:
            rnd = budget.round_by_index(s, exp, 1)
            assert rnd.charged == 0 and s.query(Episode).filter_by(round_id=rnd.id).count() == 0


def test_an_unmapped_camera_is_refused_unless_dropped(recorded, rac_cli, tmp_path):  # noqa: F811
    root = _export(recorded, "two-cameras")
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps({"cameras": {"overhead": "observation.images.overhead"}}))
    target = _target(recorded, "one-camera")
    refused = rac_cli(["import", "lerobot", "--dir", root, "--experiment", target, "--mapping", mapping])
    assert refused.exit_code == 1
    assert "'observation.images.left_wrist' is none of our cameras" in refused.output
    assert "--drop-unmapped-cameras" in refused.output and _round0(recorded, target) == []
    done = rac_cli(["import", "lerobot", "--dir", root, "--experiment", target, "--mapping", mapping,
                    "--drop-unmapped-cameras", "--json"])
    assert done.exit_code == 0, done.output
    assert json.loads(done.stdout)["dropped_cameras"] == ["observation.images.left_wrist"]
    for episode in _round0(recorded, target):
        assert set(recorded["store"].reader(episode.id).cameras) == {"overhead"}


def test_another_frame_rate_is_refused_unless_resampled(recorded):  # noqa: F811
    db, store = recorded["db"], recorded["store"]
    root = _export(recorded, "thirty-fps", fps=30)  # the 40- and 30-frame demos: 20 and 15 rows
    target = _target(recorded, "sixty-hz")
    importer = LeRobotImporter(db, store, control_hz=HZ)
    with pytest.raises(DatasetMismatch, match="runs at 30 fps and the stations at 60 Hz: pass --resample"):
        importer.import_dataset(root, target)
    assert _round0(recorded, target) == []
    summary = importer.import_dataset(root, target, resample=True)
    assert summary.resampled_from_fps == 30 and summary.frames == 70  # 20 + 15 rows at 30 fps: 40 + 30 ticks
    rows = pq.read_table(root / DATA).to_pydict()
    first = store.reader(summary.episode_ids[0])
    actions = np.asarray([a for e, a in zip(rows["episode_index"], rows["action"]) if e == 0], dtype=np.float32)
    assert np.array_equal(first.column("action"), np.repeat(actions, 2, axis=0))  # each row held for two ticks
    assert np.allclose(np.diff(first.column("t_sim")), 1 / HZ)
    shutil.rmtree(root)
