"""``rac import lerobot``: a local LeRobot v3.0 dataset becomes round-0 demonstration episodes.

Any v3.0 dataset whose state and action fit works: ours (``rac export lerobot``) or anyone's.
A mapping file (JSON) names the features to use where the names differ::

    {"state": "observation.state", "action": "action", "privileged": null,
     "cameras": {"overhead": "observation.images.top", "left_wrist": "observation.images.wrist_l"}}

Every LeRobot episode becomes one ``demo`` episode of the round with its frames (state, action,
cameras; our ``rac.*`` labels and times where the dataset has them, else ``demo`` frames of the
human on the dataset's clock) and is charged as a demonstration under Algorithm 1 (its full
length). Camera images are stored where a new image starts (``rac.image_t.*``), or on every frame
of a foreign dataset.

Each episode keeps what our export says of it (``rac/outcome``, ``rac/progress``, ``rac/milestone``,
``rac/seed``, ``rac/failure_reason``; ``rac/policy_checkpoint_id`` goes to ``initial_config`` as the
source's, since that id names a checkpoint of another database) and its wall-clock times
(``rac/t_wall_origin`` plus ``rac.t_wall``).

All or nothing: the whole dataset is checked first (version, features and their shapes, every
episode's rows, the round, its budget and the state size of the frames the experiment trains on:
its rounds and a round 0 it shares), and a dataset that does not fit gets an error naming the
feature and changes nothing. A file that cannot be read
(truncated, not JSON or parquet, the wrong shape) gets a one-line error naming the file and what is
wrong with it. A video feature the mapping does not use, and a frame rate other than the control
rate, are refused unless asked for (``drop_unmapped_cameras``, ``resample``: each control tick
then takes the dataset's newest row at or before it). The import then runs in one database
transaction; on any error it is rolled back and the frames it wrote are removed.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow.parquet as pq

from rac_core.backend import ACTION_DIM, CAMERA_NAMES
from rac_core.errors import Conflict, InvalidInput
from rac_core.vocabulary import Actor, EpisodeMode, EpisodeStatus, LabeledBy, Outcome, RoundStatus, SegmentKind
from server.interop import lerobot_format as fmt
from server.interop.lerobot_export import EXTRA_FEATURES, image_key, image_time_key
from server.station.recorder import label_runs
from storage.db import Database
from storage.framestore import Frame, FrameStore
from storage.repositories import budget, exports, segments, snapshots
from storage.repositories import episodes as episodes_repo


class DatasetMismatch(InvalidInput):
    """The dataset does not fit this experiment (names the feature in ``field``); nothing was imported."""


@dataclass(frozen=True)
class FeatureMapping:
    """Which dataset features hold our state, action, privileged vector and cameras."""

    state: str = "observation.state"
    action: str = "action"
    privileged: str | None = "observation.privileged"  # None or absent from the dataset: none
    cameras: tuple[tuple[str, str], ...] = tuple((c, image_key(c)) for c in CAMERA_NAMES)  # (ours, theirs)

    @classmethod
    def from_file(cls, path: Path) -> FeatureMapping:
        """A mapping from a JSON file (keys: state, action, privileged, cameras)."""
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise InvalidInput(f"cannot read the mapping file {path}: {exc}", field="mapping") from None
        unknown = set(raw) - {"state", "action", "privileged", "cameras"}
        if not isinstance(raw, dict) or unknown:
            raise InvalidInput(f"the mapping file has unknown keys {sorted(unknown)}; it takes state, action, "
                               "privileged and cameras", field="mapping")
        cameras = raw.get("cameras", {c: image_key(c) for c in CAMERA_NAMES})
        bad = set(cameras) - set(CAMERA_NAMES)
        if bad:
            raise InvalidInput(f"the mapping names cameras {sorted(bad)}; ours are {list(CAMERA_NAMES)}",
                               field="mapping.cameras")
        return cls(raw.get("state", cls.state), raw.get("action", cls.action), raw.get("privileged", cls.privileged),
                   tuple(cameras.items()))


@dataclass(frozen=True)
class ImportSummary:
    """What an import added."""

    episode_ids: tuple[int, ...]
    frames: int
    charged: int  # frames charged to the round
    round_id: int
    seconds: float
    dropped_cameras: tuple[str, ...] = ()  # dataset video features left out (drop_unmapped_cameras)
    resampled_from_fps: float | None = None  # the dataset's rate, where it was resampled to the control rate


@dataclass
class _Plan:
    """A checked dataset: what to read for each of our fields."""

    root: Path
    info: dict[str, Any]
    episodes: list[dict[str, Any]]
    state: str
    action: str
    privileged: str | None
    cameras: dict[str, str]  # ours -> dataset video key
    ours: bool  # the dataset carries our rac.* features
    dropped: tuple[str, ...] = ()  # video features no camera of ours takes
    fps: float = 0.0  # the dataset's frame rate (Hz)
    hz: float | None = None  # the rate frames are written at (None: the dataset's own)


class LeRobotImporter:
    """Reads a local LeRobot v3.0 dataset into the DB and the frame store as round-0 demos."""

    def __init__(self, db: Database, store: FrameStore, *, control_hz: float | None = None) -> None:
        self.db = db
        self.store = store
        self.control_hz = control_hz  # the stations' control rate (Hz); None: take the dataset's rate as it is

    def import_dataset(
        self,
        root: Path,
        experiment_id: int,
        *,
        round_index: int = 0,
        mapping: FeatureMapping | None = None,
        progress: Callable[[int, int], None] | None = None,
        drop_unmapped_cameras: bool = False,
        resample: bool = False,
    ) -> ImportSummary:
        """Import every episode of the dataset at ``root``; DatasetMismatch (nothing changed) if it does not fit.

        ``drop_unmapped_cameras``: import without the dataset's video features no camera of ours
        takes (else refused); ``resample``: write a dataset of another frame rate at the control rate
        (else refused).
        """
        started = time.perf_counter()
        plan = self._check(Path(root), mapping or FeatureMapping(), drop_unmapped_cameras=drop_unmapped_cameras,
                           resample=resample)
        episodes = {e["episode_index"]: e for e in plan.episodes}
        rows = self._read_rows(plan)
        ticks = {i: _ticks(np.asarray(r["timestamp"], dtype=np.float64), plan.fps, plan.hz) for i, r in rows.items()}
        total = sum(len(t) for t in ticks.values())
        with self.db.session() as session:
            source = exports.export_source(session, experiment_id)
            rnd = budget.round_by_index(session, experiment_id, round_index)
            round_id = rnd.id
            self._check_round(rnd, [len(ticks[i]) for i in sorted(rows)])
            self._check_state_size(session, rnd, plan)
            written: list[int] = []
            done = charged = 0
            try:
                for index in sorted(rows):
                    meta = episodes[index]
                    initial = {"imported_from": "lerobot", "dataset": str(plan.root), "lerobot_episode_index": int(index)}
                    if meta.get("rac/policy_checkpoint_id") is not None:  # another database's checkpoint id
                        initial["source_policy_checkpoint_id"] = int(meta["rac/policy_checkpoint_id"])
                    if meta.get("rac/episode_id") is not None:
                        initial["source_episode_id"] = int(meta["rac/episode_id"])
                    seed = meta.get("rac/seed")
                    episode = budget.start_episode(session, round_id, mode=EpisodeMode.DEMO, initial_config=initial,
                                                   seed=int(seed) if seed is not None else None)
                    written.append(episode.id)
                    labels, progress_max = self._write_frames(plan, episode.id, meta, rows[index], ticks[index])
                    for kind, first, last in label_runs(labels):
                        segments.create_segment(session, episode.id, kind=SegmentKind(kind), first_frame=first,
                                                last_frame=last, labeled_by=LabeledBy.OPERATOR)
                    n = len(labels)
                    actors = rows[index].get("rac.actor")
                    humans = n if actors is None else sum(1 for r in ticks[index] if actors[r] == Actor.HUMAN.value)
                    outcome = meta.get("rac/outcome") or Outcome.SUCCESS.value  # a foreign demo: a success
                    if meta.get("rac/progress") is not None:
                        progress_max = int(meta["rac/progress"])
                    milestone = meta.get("rac/milestone")
                    _, entry = budget.finish_episode(
                        session, episode.id, outcome=Outcome(outcome),
                        progress=progress_max if progress_max is not None else len(source.subtasks),
                        length=n, human_frames=humans, intervened=False,
                        status=EpisodeStatus.COMPLETE, milestone=int(milestone) if milestone is not None else None,
                        failure_reason=meta.get("rac/failure_reason") or None)
                    charged += entry.frames if entry is not None else 0
                    done += n
                    if progress is not None:
                        progress(done, total)
            except BaseException:
                session.rollback()
                for episode_id in written:
                    shutil.rmtree(self.store.episode_dir(episode_id), ignore_errors=True)
                raise
        return ImportSummary(tuple(written), done, charged, round_id, time.perf_counter() - started, plan.dropped,
                             plan.fps if plan.hz is not None and plan.hz != plan.fps else None)

    # -- checks, before anything is written ----------------------------------------------------
    def _check(self, root: Path, mapping: FeatureMapping, *, drop_unmapped_cameras: bool = False,
               resample: bool = False) -> _Plan:
        if not (root / fmt.INFO_PATH).is_file():
            raise DatasetMismatch(f"{root} is not a LeRobot dataset: no {fmt.INFO_PATH}", field="dir")
        info = _json_object(root / fmt.INFO_PATH)
        version = info.get("codebase_version")
        if version != fmt.CODEBASE_VERSION:
            raise DatasetMismatch(f"the dataset is LeRobot {version}; this imports {fmt.CODEBASE_VERSION} "
                                  "(lerobot's convert_dataset_v21_to_v30 converts older ones)",
                                  field="codebase_version")
        features = info.get("features", {})
        where = root / fmt.INFO_PATH
        if not isinstance(features, dict) or not all(isinstance(f, dict) for f in features.values()):
            raise DatasetMismatch(f"{where}: 'features' must be an object of feature objects, got "
                                  f"{type(features).__name__}", field="features")
        fps = info.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < 10_000:
            raise DatasetMismatch(f"{where}: 'fps' must be a positive number of frames per second, got {fps!r}",
                                  field="fps")
        hz = self.control_hz
        if hz is not None and abs(float(fps) - hz) > 1e-6:
            if not resample:
                raise DatasetMismatch(f"the dataset runs at {fps:g} fps and the stations at {hz:g} Hz: pass "
                                      f"--resample to write it at {hz:g} Hz (each tick takes the newest row at "
                                      "or before it), or export it at that rate", field="fps")
        else:
            hz = None
        self._vector(features, mapping.action, ACTION_DIM, "action")
        self._vector(features, mapping.state, None, "state")
        privileged = mapping.privileged if mapping.privileged in features else None
        if privileged is not None:
            self._vector(features, privileged, None, "privileged")
        cameras = {}
        for ours, theirs in mapping.cameras:
            if theirs not in features:
                continue
            ft = features[theirs]
            shape = list(ft.get("shape", []))
            if ft.get("dtype") != "video" or len(shape) != 3 or 3 not in (shape[0], shape[2]):
                raise DatasetMismatch(f"feature {theirs!r} (camera {ours}) must be an RGB video, got dtype "
                                      f"{ft.get('dtype')!r} with shape {shape}", field=theirs)
            cameras[ours] = theirs
        unmapped = tuple(k for k, f in features.items() if f.get("dtype") == "video" and k not in cameras.values())
        if unmapped and not drop_unmapped_cameras:
            raise DatasetMismatch(f"the dataset's video {', '.join(map(repr, unmapped))} is none of our cameras "
                                  f"({', '.join(CAMERA_NAMES)}): name it in a mapping file's cameras, or pass "
                                  "--drop-unmapped-cameras to import without it", field=unmapped[0])
        if cameras and not isinstance(info.get("video_path"), str):
            raise DatasetMismatch(f"{where}: 'video_path' must name the video files, got {info.get('video_path')!r}",
                                  field="video_path")
        episodes = self._episodes(root, cameras)
        if not episodes:
            raise DatasetMismatch("the dataset has no episodes", field="meta/episodes")
        return _Plan(root, info, episodes, mapping.state, mapping.action, privileged, cameras,
                     ours="rac.segment" in features, dropped=unmapped, fps=float(fps), hz=hz)

    @staticmethod
    def _episodes(root: Path, cameras: dict[str, str]) -> list[dict[str, Any]]:
        """Every row of meta/episodes, each file checked: readable, the columns the import reads."""
        needed = ["episode_index", "length", *(f"videos/{key}/{part}" for key in cameras.values()
                                               for part in ("chunk_index", "file_index", "from_timestamp"))]
        rows = []
        for path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            table = _parquet(path)
            missing = [c for c in needed if c not in table.column_names]
            if missing:
                raise DatasetMismatch(f"{path}: lacks column {missing[0]!r} (episodes need {', '.join(needed)})",
                                      field="meta/episodes")
            for row in table.to_pylist():
                bad = _bad_episode_meta(row)
                if bad:
                    raise DatasetMismatch(f"{path}: episode {row.get('episode_index')!r}: {bad}", field="meta/episodes")
                rows.append(row)
        return sorted(rows, key=lambda r: r["episode_index"])

    def _check_state_size(self, session: Any, rnd: Any, plan: _Plan) -> None:
        """The dataset's state must be as wide as the frames the experiment already holds: its rounds
        and the round 0 it shares (``ROUND0_FROM``) are the snapshots D_0..k one policy trains on."""
        dim = int(plan.info["features"][plan.state]["shape"][0])
        pools: list[dict[str, int]] = [{"experiment_id": rnd.experiment_id}]
        source = snapshots.round0_source(session, rnd.experiment_id)
        if source is not None:
            pools.append({"round_id": budget.round_by_index(session, source, 0).id})
        for where in pools:
            held = self._held_state(session, where)
            if held is None:
                continue
            episode, held_dim = held
            if held_dim != dim:
                what = "demos" if EpisodeMode(episode.mode) == EpisodeMode.DEMO else "frames"
                raise DatasetMismatch(
                    f"feature {plan.state!r} (state) is {dim}-D but round {episode.round.index} (id "
                    f"{episode.round_id}) of experiment {episode.round.experiment_id} already holds {held_dim}-D "
                    f"{what} (episode {episode.id}): one policy cannot train on both", field=plan.state)
            return

    def _held_state(self, session: Any, where: dict[str, int]) -> tuple[Any, int] | None:
        """The first episode with frames among ``where``'s (an experiment, a round) and its state size."""
        for episode in episodes_repo.list_episodes(session, offset=0, limit=50, **where).items:
            if self.store.committed_frames(episode.id):
                return episode, self.store.reader(episode.id).state_dim
        return None

    @staticmethod
    def _vector(features: dict[str, Any], key: str, dim: int | None, what: str) -> None:
        if key not in features:
            raise DatasetMismatch(f"the dataset has no feature {key!r} for the {what} (features: "
                                  f"{sorted(features)}); a mapping file can name another", field=key)
        ft = features[key]
        shape = list(ft.get("shape", []))
        if ft.get("dtype") not in ("float32", "float64") or len(shape) != 1:
            raise DatasetMismatch(f"feature {key!r} ({what}) must be a float vector, got dtype {ft.get('dtype')!r} "
                                  f"with shape {shape}", field=key)
        if dim is not None and shape[0] != dim:
            raise DatasetMismatch(f"feature {key!r} ({what}) has shape {shape}; the station's {what} is {dim}-D "
                                  f"(left and right arm: 3 position, 3 rotation, 1 gripper)", field=key)

    @staticmethod
    def _check_round(rnd: Any, lengths: list[int]) -> None:
        if rnd.status != RoundStatus.COLLECTING:
            raise Conflict(f"round {rnd.index} is {rnd.status.value}: demos can only be imported into a "
                           "collecting round", round_id=rnd.id)
        # as if recorded one after the other: each episode must start while the round still collects
        charged = rnd.charged
        for k, n in enumerate(lengths):
            if charged >= rnd.budget:
                raise Conflict(f"round {rnd.index} has {rnd.budget - rnd.charged} frames of budget left; the "
                               f"dataset's episodes from #{k} on would start after it is spent "
                               f"({sum(lengths)} frames in {len(lengths)} episodes)", round_id=rnd.id)
            charged += n

    def _read_rows(self, plan: _Plan) -> dict[int, dict[str, Any]]:
        """Every episode's rows (no images), checked: contiguous frame indices, finite vectors."""
        features = plan.info["features"]
        wanted = [k for k in (plan.state, plan.action, plan.privileged, "timestamp", "frame_index", "episode_index",
                              *EXTRA_FEATURES, *(image_time_key(c) for c in plan.cameras)) if k and k in features]
        files = sorted((plan.root / "data").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetMismatch("the dataset has no data files", field="data")
        out: dict[int, dict[str, Any]] = {}
        for path in files:
            table = _parquet(path)
            missing = [k for k in wanted if k not in table.column_names]
            if missing:
                raise DatasetMismatch(f"{path}: lacks column {missing[0]!r}, a feature of {fmt.INFO_PATH}",
                                      field=missing[0])
            table = table.select(wanted)
            for key in (plan.state, plan.action, plan.privileged):
                if key:
                    _check_width(path, table.column(key), features[key]["shape"][0], key)
            episode_index = table.column("episode_index").to_numpy()
            for index in np.unique(episode_index):
                part = table.filter(episode_index == index)
                cols = {k: _column(part.column(k)) for k in wanted}
                have = out.setdefault(int(index), {k: [] for k in wanted})
                for k, v in cols.items():
                    have[k].append(v)
        result = {}
        lengths = {e["episode_index"]: e["length"] for e in plan.episodes}
        for index, parts in out.items():
            cols = {k: np.concatenate(v) if not isinstance(v[0], list) else sum(v, []) for k, v in parts.items()}
            n = len(cols["frame_index"])
            if index not in lengths or lengths[index] != n:
                raise DatasetMismatch(f"episode {index} has {n} rows in data/ but meta/episodes says "
                                      f"{lengths.get(index)}", field="meta/episodes")
            if not np.array_equal(cols["frame_index"], np.arange(n)):
                raise DatasetMismatch(f"episode {index}: frame_index is not 0..{n - 1}", field="frame_index")
            for key, what in ((plan.state, "state"), (plan.action, "action"), (plan.privileged, "privileged")):
                if key and not np.all(np.isfinite(cols[key])):
                    raise DatasetMismatch(f"episode {index}: feature {key!r} ({what}) has NaN or infinite values",
                                          field=key)
            result[index] = cols
        missing = set(lengths) - set(result)
        if missing:
            raise DatasetMismatch(f"episodes {sorted(missing)[:10]} have no rows in data/", field="data")
        return result

    # -- writing -----------------------------------------------------------------------------------
    def _write_frames(self, plan: _Plan, episode_id: int, meta: dict[str, Any], cols: dict[str, Any],
                      ticks: np.ndarray) -> tuple[list[str], int | None]:
        """The episode's frames into the frame store (frame i from row ``ticks[i]``); returns the segment
        labels and the furthest progress."""
        if self.store.committed_frames(episode_id):  # left by an import that crashed before committing
            shutil.rmtree(self.store.episode_dir(episode_id))
        n = len(ticks)
        ts = np.asarray(cols["timestamp"], dtype=np.float64)
        images = {cam: _decode(plan.root, plan.info, meta, key, ts[ticks]) for cam, key in plan.cameras.items()}
        last_t = {cam: None for cam in plan.cameras}
        origin = meta.get("rac/t_wall_origin")
        origin = float(origin) if origin is not None else 0.0  # an older export's t_wall is absolute
        # resampled: frame i is at tick i of the control rate from the episode's first row
        clock = ts[0] + np.arange(n) / plan.hz if plan.hz is not None else None
        labels: list[str] = []
        progress = None
        with self.store.open_writer(episode_id) as writer:
            for i in range(n):
                r = int(ticks[i])
                cams, times = {}, {}
                for cam, frames in images.items():
                    image = next(frames)
                    t = float(cols[image_time_key(cam)][r]) if image_time_key(cam) in cols else float(ts[r])
                    if not np.isnan(t) and t != last_t[cam]:
                        cams[cam], times[cam] = image, t
                        last_t[cam] = t
                segment = str(cols["rac.segment"][r]) if "rac.segment" in cols else SegmentKind.DEMO.value
                proposed = str(cols["rac.proposed_segment"][r]) if "rac.proposed_segment" in cols else ""
                subtask = int(cols["rac.subtask"][r]) if "rac.subtask" in cols else 0
                prog = int(cols["rac.progress"][r]) if "rac.progress" in cols else 0
                progress = prog if "rac.progress" in cols else None
                t_sim = float(cols["rac.t_sim"][r]) if "rac.t_sim" in cols else float(ts[r])
                t_wall = origin + float(cols["rac.t_wall"][r]) if "rac.t_wall" in cols else float(ts[r])
                if clock is not None:
                    t_sim = t_wall = float(clock[i])
                writer.append(Frame(
                    frame_index=i,
                    t_wall=t_wall,
                    t_sim=t_sim,
                    state=np.asarray(cols[plan.state][r], dtype=np.float32),
                    action=np.asarray(cols[plan.action][r], dtype=np.float32),
                    actor=Actor(str(cols["rac.actor"][r])) if "rac.actor" in cols else Actor.HUMAN,
                    segment=SegmentKind(segment),
                    proposed_segment=SegmentKind(proposed) if proposed else None,
                    subtask=subtask,
                    progress=prog,
                    phase=str(cols["rac.phase"][r]) if "rac.phase" in cols else "demo",
                    clutch=bool(cols["rac.clutch"][r]) if "rac.clutch" in cols else True,
                    late_ms=float(cols["rac.late_ms"][r]) if "rac.late_ms" in cols else 0.0,
                    privileged=np.asarray(cols[plan.privileged][r], dtype=np.float32) if plan.privileged else None,
                    cameras=cams,
                    camera_times=times,
                ))
                labels.append(segment)
            committed = writer.close()
        if committed != n:
            raise Conflict(f"episode {episode_id}: {committed} of {n} imported frames were committed",
                           episode_id=episode_id)
        return labels, progress


def _ticks(ts: np.ndarray, fps: float, hz: float | None) -> np.ndarray:
    """The row each written frame takes: every row, or (resampled to ``hz``) per control tick from the
    first row's time, the newest row at or before it, up to the episode's last row's time plus a frame."""
    if hz is None or len(ts) == 0:
        return np.arange(len(ts))
    span = ts[-1] - ts[0] + 1.0 / fps
    grid = ts[0] + np.arange(int(np.floor(span * hz + 1e-3))) / hz  # timestamps are float32: allow their error
    return np.maximum(np.searchsorted(ts, grid + 1e-4, side="right") - 1, 0)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _json_object(path: Path) -> dict[str, Any]:
    """A JSON file that must hold an object; DatasetMismatch naming the file otherwise."""
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise DatasetMismatch(f"{path}: cannot be read ({_one_line(exc)})", field=path.name) from None
    except ValueError as exc:  # truncated, or not JSON at all
        raise DatasetMismatch(f"{path}: is not valid JSON ({_one_line(exc)})", field=path.name) from None
    if not isinstance(data, dict):
        raise DatasetMismatch(f"{path}: holds a JSON {type(data).__name__}, not the object LeRobot writes",
                              field=path.name)
    return data


def _parquet(path: Path):
    """A parquet file's table; DatasetMismatch naming the file when it is truncated or not parquet."""
    import pyarrow as pa

    try:
        return pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise DatasetMismatch(f"{path}: is not a readable parquet file ({_one_line(exc)})", field=path.name) from None


def _check_width(path: Path, column, width: int, key: str) -> None:
    """Every row of a vector feature holds ``width`` numbers (the shape info.json gives it)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    kind = column.type
    if pa.types.is_fixed_size_list(kind):
        widths = {kind.list_size}
    elif pa.types.is_list(kind) or pa.types.is_large_list(kind):
        widths = set(pc.unique(pc.list_value_length(column)).to_pylist())
    else:
        raise DatasetMismatch(f"{path}: column {key!r} holds {kind}, not vectors", field=key)
    if widths - {width}:
        raise DatasetMismatch(f"{path}: column {key!r} has rows of {sorted(widths - {width})[0]} values; "
                              f"{fmt.INFO_PATH} gives it {width}", field=key)


def _bad_episode_meta(row: dict[str, Any]) -> str | None:
    """What is wrong with an episode row's entries the import reads (None: nothing)."""
    if not isinstance(row.get("episode_index"), int) or not isinstance(row.get("length"), int) or row["length"] < 0:
        return "episode_index and length must be integers"
    if row.get("rac/outcome") not in (None, "", *(o.value for o in Outcome)):
        return f"rac/outcome must be one of {[o.value for o in Outcome]}, got {row.get('rac/outcome')!r}"
    for key in ("rac/progress", "rac/milestone", "rac/seed", "rac/policy_checkpoint_id"):
        if row.get(key) is not None and (isinstance(row[key], bool) or not isinstance(row[key], int)):
            return f"{key} must be an integer, got {row[key]!r}"
    origin = row.get("rac/t_wall_origin")
    if origin is not None and (not isinstance(origin, (int, float)) or not np.isfinite(origin)):
        return f"rac/t_wall_origin must be a finite number, got {origin!r}"
    return None


def _column(array) -> Any:
    """A parquet column as numpy (vectors 2-D) or, for strings, a list."""
    import pyarrow as pa

    if pa.types.is_fixed_size_list(array.type):
        flat = array.combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return flat.astype(np.float64).reshape(len(array), array.type.list_size)
    if pa.types.is_list(array.type):
        return np.asarray(array.to_pylist(), dtype=np.float64)
    if pa.types.is_string(array.type) or pa.types.is_large_string(array.type):
        return array.to_pylist()
    return array.to_numpy()


def _decode(root: Path, info: dict[str, Any], meta: dict[str, Any], key: str, ts: np.ndarray) -> Iterator[np.ndarray]:
    """The RGB frame of each row of an episode, in row order, decoded as the rows are written."""
    try:
        path = root / info["video_path"].format(video_key=key, chunk_index=meta[f"videos/{key}/chunk_index"],
                                               file_index=meta[f"videos/{key}/file_index"])
    except (KeyError, IndexError, ValueError) as exc:
        raise DatasetMismatch(f"{root / fmt.INFO_PATH}: 'video_path' does not name {key!r}'s file "
                              f"({_one_line(exc)})", field=key) from None
    if not path.is_file():
        raise DatasetMismatch(f"{path}: video of feature {key!r} is missing", field=key)
    start = float(meta[f"videos/{key}/from_timestamp"])
    tolerance = 1.0 / (2 * float(info["fps"]))  # the frame nearest each row's time
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError, ValueError) as exc:
        raise DatasetMismatch(f"{path}: is not a readable video ({_one_line(exc)})", field=key) from None
    with container:
        try:
            stream = container.streams.video[0]
            container.seek(int(max(0.0, start - 1.0) / stream.time_base), stream=stream, backward=True)
            frames = container.decode(stream)
        except (av.FFmpegError, IndexError, ValueError) as exc:
            raise DatasetMismatch(f"{path}: is not a readable video ({_one_line(exc)})", field=key) from None
        current = None
        current_t = -np.inf
        for t in ts:
            target = start + float(t)
            while current_t < target - tolerance:
                try:
                    frame = next(frames)
                except StopIteration:
                    raise DatasetMismatch(f"{path}: video of {key!r} ends at {max(current_t, 0.0):.3f} s, before "
                                          f"{target:.3f} s (truncated?)", field=key) from None
                except (av.FFmpegError, ValueError) as exc:
                    raise DatasetMismatch(f"{path}: video of {key!r} cannot be decoded past {max(current_t, 0.0):.3f} "
                                          f"s ({_one_line(exc)})", field=key) from None
                current_t = float(frame.pts * stream.time_base)
                current = frame
            assert current is not None
            yield current.to_ndarray(format="rgb24")
