"""The LeRobot dataset format v3.0, as ``lerobot/datasets/utils.py`` and ``lerobot_dataset.py`` define it.

Written from reading lerobot's sources (``LeRobotDatasetMetadata``, ``create_empty_dataset_info``,
``get_hf_features_from_features``, ``compute_stats``); nothing here imports lerobot. A dataset
root holds::

    meta/info.json                                   codebase_version "v3.0", fps, features, paths
    meta/stats.json                                  per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                               pandas frame: index = task string, column task_index
    meta/episodes/chunk-000/file-000.parquet         one row per episode: length, tasks, where its rows
                                                     and video frames are, per-episode stats/...
    data/chunk-000/file-000.parquet                  one row per frame, many episodes per file
    videos/{video_key}/chunk-000/file-000.mp4        many episodes per file, one after the other

A file rolls over to ``file-001`` past ``data_files_size_in_mb`` / ``video_files_size_in_mb`` and a
chunk after ``chunks_size`` files. An episode's video frames start at ``from_timestamp`` in its file;
lerobot decodes the frame of a row at ``from_timestamp + timestamp`` within ``tolerance_s`` (1e-4 s),
and its default decoder (torchcodec) turns times into frame numbers at the file's average rate, so
timestamps must lie on the ``1 / fps`` grid.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_SIZE_MB = 100  # a data parquet file rolls over past this size (MB)
VIDEO_FILE_SIZE_MB = 200  # a video file rolls over past this size (MB)
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # the q01..q99 entries of stats.json
TIMESTAMP_TOLERANCE_S = 1e-4  # lerobot's default tolerance between a row's time and its video frame (s)

# the features every lerobot dataset has
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
ARROW_TYPES = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "int32": pa.int32(),
               "bool": pa.bool_(), "string": pa.string()}


def chunk_file(n: int) -> tuple[int, int]:
    """The (chunk_index, file_index) of the n-th file of a kind (0-based)."""
    return n // CHUNKS_SIZE, n % CHUNKS_SIZE


def arrow_type(feature: dict[str, Any]) -> pa.DataType:
    """The parquet column type of a non-video feature (what ``datasets`` reads it back as)."""
    base = ARROW_TYPES[feature["dtype"]]
    shape = list(feature["shape"])
    if shape == [1]:
        return base
    if len(shape) == 1:
        return pa.list_(base, shape[0])  # datasets' Sequence(length=n): a fixed-size list
    raise ValueError(f"only scalar and 1-D features are written, got shape {shape}")


def feature_stats(values: np.ndarray, *, image: bool = False) -> dict[str, list]:
    """lerobot's statistics of one feature: per dimension (per channel, in [0, 1], for images).

    ``values``: (N, D) for vectors, (N,) for scalars, (N, H, W, 3) uint8 for images. The result
    holds lists shaped like lerobot's: (D,) for vectors, (1,) for scalars, (3, 1, 1) for images.
    """
    if image:
        x = values.astype(np.float64).reshape(-1, 3) / 255.0  # pixels x channels
        shape: tuple[int, ...] = (3, 1, 1)
    else:
        x = values.astype(np.float64).reshape(len(values), -1)
        shape = (x.shape[1],)
    stats = {
        "min": x.min(axis=0), "max": x.max(axis=0), "mean": x.mean(axis=0), "std": x.std(axis=0),
        **{f"q{int(round(q * 100)):02d}": np.quantile(x, q, axis=0) for q in QUANTILES},
    }
    out = {k: v.reshape(shape).tolist() for k, v in stats.items()}
    out["count"] = [int(len(values))]
    return out


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented JSON, creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False) + "\n")


def write_tasks(root: Path, tasks: list[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``.

    lerobot reads it with ``pandas.read_parquet`` and looks tasks up by the frame's index, so the
    task strings must be the pandas index: the schema carries pandas' metadata saying so.
    """
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema([("task_index", pa.int64()), ("__index_level_0__", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    table = pa.table({"task_index": list(range(len(tasks))), "__index_level_0__": tasks}, schema=schema)
    path = root / TASKS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task string of a dataset (its pandas index, whatever that column is named)."""
    table = pq.read_table(root / TASKS_PATH)
    meta = json.loads((table.schema.metadata or {}).get(b"pandas", b"{}"))
    index_cols = [c for c in meta.get("index_columns", []) if isinstance(c, str)]
    names = [c for c in table.column_names if c != "task_index"]
    col = index_cols[0] if index_cols else ("task" if "task" in names else names[0])
    return {int(i): str(t) for i, t in zip(table.column("task_index").to_pylist(), table.column(col).to_pylist())}


def read_info(root: Path) -> dict[str, Any]:
    """``meta/info.json`` of a dataset."""
    return json.loads((root / INFO_PATH).read_text())


def read_episodes(root: Path) -> list[dict[str, Any]]:
    """Every row of ``meta/episodes/*/*.parquet``, in episode order."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    rows = [row for f in files for row in pq.read_table(f).to_pylist()]
    return sorted(rows, key=lambda r: r["episode_index"])
