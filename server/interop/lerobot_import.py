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

All or nothing: the whole dataset is checked first (version, features and their shapes, every
episode's rows, the round and its budget), and a dataset that does not fit gets an error naming
the feature and changes nothing. The import then runs in one database transaction; on any error
it is rolled back and the frames it wrote are removed.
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
from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.vocabulary import Actor, EpisodeMode, EpisodeStatus, LabeledBy, Outcome, RoundStatus, SegmentKind
from server.interop import lerobot_format as fmt
from server.interop.lerobot_export import EXTRA_FEATURES, image_key, image_time_key
from server.station.recorder import label_runs
from storage.db import Database
from storage.framestore import Frame, FrameStore
from storage.repositories import budget, exports, segments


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


class LeRobotImporter:
    """Reads a local LeRobot v3.0 dataset into the DB and the frame store as round-0 demos."""

    def __init__(self, db: Database, store: FrameStore) -> None:
        self.db = db
        self.store = store

    def import_dataset(
        self,
        root: Path,
        experiment_id: int,
        *,
        round_index: int = 0,
        mapping: FeatureMapping | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> ImportSummary:
        """Import every episode of the dataset at ``root``; DatasetMismatch (nothing changed) if it does not fit."""
        started = time.perf_counter()
        plan = self._check(Path(root), mapping or FeatureMapping())
        episodes = {e["episode_index"]: e for e in plan.episodes}
        rows = self._read_rows(plan)
        total = sum(len(r["frame_index"]) for r in rows.values())
        with self.db.session() as session:
            source = exports.export_source(session, experiment_id)
            rnd = budget.round_by_index(session, experiment_id, round_index)
            round_id = rnd.id
            self._check_round(rnd, [len(rows[i]["frame_index"]) for i in sorted(rows)])
            written: list[int] = []
            done = charged = 0
            try:
                for index in sorted(rows):
                    episode = budget.start_episode(
                        session, round_id, mode=EpisodeMode.DEMO,
                        initial_config={"imported_from": "lerobot", "dataset": str(plan.root),
                                        "lerobot_episode_index": int(index)})
                    written.append(episode.id)
                    labels, progress_max = self._write_frames(plan, episode.id, episodes[index], rows[index])
                    for kind, first, last in label_runs(labels):
                        segments.create_segment(session, episode.id, kind=SegmentKind(kind), first_frame=first,
                                                last_frame=last, labeled_by=LabeledBy.OPERATOR)
                    n = len(labels)
                    humans = sum(1 for a in rows[index].get("rac.actor", ["human"] * n) if a == Actor.HUMAN.value)
                    _, entry = budget.finish_episode(
                        session, episode.id, outcome=Outcome.SUCCESS,
                        progress=progress_max if progress_max is not None else len(source.subtasks),
                        length=n, human_frames=n if not plan.ours else humans, intervened=False,
                        status=EpisodeStatus.COMPLETE)
                    charged += entry.frames if entry is not None else 0
                    done += n
                    if progress is not None:
                        progress(done, total)
            except BaseException:
                session.rollback()
                for episode_id in written:
                    shutil.rmtree(self.store.episode_dir(episode_id), ignore_errors=True)
                raise
        return ImportSummary(tuple(written), done, charged, round_id, time.perf_counter() - started)

    # -- checks, before anything is written ----------------------------------------------------
    def _check(self, root: Path, mapping: FeatureMapping) -> _Plan:
        if not (root / fmt.INFO_PATH).is_file():
            raise DatasetMismatch(f"{root} is not a LeRobot dataset: no {fmt.INFO_PATH}", field="dir")
        info = fmt.read_info(root)
        version = info.get("codebase_version")
        if version != fmt.CODEBASE_VERSION:
            raise DatasetMismatch(f"the dataset is LeRobot {version}; this imports {fmt.CODEBASE_VERSION} "
                                  "(lerobot's convert_dataset_v21_to_v30 converts older ones)",
                                  field="codebase_version")
        features = info.get("features", {})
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
        episodes = fmt.read_episodes(root)
        if not episodes:
            raise DatasetMismatch("the dataset has no episodes", field="meta/episodes")
        return _Plan(root, info, episodes, mapping.state, mapping.action, privileged, cameras,
                     ours="rac.segment" in features)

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
            table = pq.read_table(path, columns=wanted)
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
    def _write_frames(self, plan: _Plan, episode_id: int, meta: dict[str, Any],
                      cols: dict[str, Any]) -> tuple[list[str], int | None]:
        """The episode's frames into the frame store; returns the segment labels and the furthest progress."""
        if self.store.committed_frames(episode_id):  # left by an import that crashed before committing
            shutil.rmtree(self.store.episode_dir(episode_id))
        n = len(cols["frame_index"])
        ts = np.asarray(cols["timestamp"], dtype=np.float64)
        images = {cam: _decode(plan.root, plan.info, meta, key, ts) for cam, key in plan.cameras.items()}
        last_t = {cam: None for cam in plan.cameras}
        labels: list[str] = []
        progress = None
        with self.store.open_writer(episode_id) as writer:
            for i in range(n):
                cams, times = {}, {}
                for cam, frames in images.items():
                    image = next(frames)
                    t = float(cols[image_time_key(cam)][i]) if image_time_key(cam) in cols else float(ts[i])
                    if not np.isnan(t) and t != last_t[cam]:
                        cams[cam], times[cam] = image, t
                        last_t[cam] = t
                segment = str(cols["rac.segment"][i]) if "rac.segment" in cols else SegmentKind.DEMO.value
                proposed = str(cols["rac.proposed_segment"][i]) if "rac.proposed_segment" in cols else ""
                subtask = int(cols["rac.subtask"][i]) if "rac.subtask" in cols else 0
                prog = int(cols["rac.progress"][i]) if "rac.progress" in cols else 0
                progress = prog if "rac.progress" in cols else None
                writer.append(Frame(
                    frame_index=i,
                    t_wall=float(cols["rac.t_wall"][i]) if "rac.t_wall" in cols else float(ts[i]),
                    t_sim=float(cols["rac.t_sim"][i]) if "rac.t_sim" in cols else float(ts[i]),
                    state=np.asarray(cols[plan.state][i], dtype=np.float32),
                    action=np.asarray(cols[plan.action][i], dtype=np.float32),
                    actor=Actor(str(cols["rac.actor"][i])) if "rac.actor" in cols else Actor.HUMAN,
                    segment=SegmentKind(segment),
                    proposed_segment=SegmentKind(proposed) if proposed else None,
                    subtask=subtask,
                    progress=prog,
                    phase=str(cols["rac.phase"][i]) if "rac.phase" in cols else "demo",
                    clutch=bool(cols["rac.clutch"][i]) if "rac.clutch" in cols else True,
                    late_ms=float(cols["rac.late_ms"][i]) if "rac.late_ms" in cols else 0.0,
                    privileged=np.asarray(cols[plan.privileged][i], dtype=np.float32) if plan.privileged else None,
                    cameras=cams,
                    camera_times=times,
                ))
                labels.append(segment)
            committed = writer.close()
        if committed != n:
            raise Conflict(f"episode {episode_id}: {committed} of {n} imported frames were committed",
                           episode_id=episode_id)
        return labels, progress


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
    path = root / info["video_path"].format(video_key=key, chunk_index=meta[f"videos/{key}/chunk_index"],
                                           file_index=meta[f"videos/{key}/file_index"])
    if not path.is_file():
        raise NotFound(f"video {path} of feature {key!r} is missing", field=key)
    start = float(meta[f"videos/{key}/from_timestamp"])
    tolerance = 1.0 / (2 * float(info["fps"]))  # the frame nearest each row's time
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(int(max(0.0, start - 1.0) / stream.time_base), stream=stream, backward=True)
        frames = container.decode(stream)
        current = None
        current_t = -np.inf
        for t in ts:
            target = start + float(t)
            while current_t < target - tolerance:
                try:
                    frame = next(frames)
                except StopIteration:
                    raise DatasetMismatch(f"video {path.name} of {key!r} ends before {target:.3f} s",
                                          field=key) from None
                current_t = float(frame.pts * stream.time_base)
                current = frame
            assert current is not None
            yield current.to_ndarray(format="rgb24")
