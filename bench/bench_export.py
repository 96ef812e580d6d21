"""Export benchmark: frames/s of ``rac export lerobot`` against reading the same frames from our store.

Records ``--episodes`` demo episodes of ``--frames`` frames each into a temporary SQLite database
and frame store as the station does (60 Hz state, action and privileged vectors; three 224x224
cameras at 15 Hz, JPEG in the store), then prints:

1. reading every frame back through ``FrameReader.frame`` (camera JPEGs decoded): frames/s;
2. exporting the same frames as a LeRobot v3.0 dataset with each ``--codec``: frames/s, the
   ratio to (1), and the dataset's size. The export decodes each stored image once and encodes
   one video frame per camera per row (cameras held from 15 Hz to the 60 fps grid).

Usage: ``python bench/bench_export.py [--episodes 3] [--frames 600] [--codec h264 --codec av1]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from rac_core.backend import CAMERA_NAMES
from rac_core.vocabulary import Actor, EpisodeMode, Outcome, Protocol, SegmentKind
from server.interop.lerobot_export import LeRobotExporter
from storage import migrate
from storage.db import Database
from storage.framestore import Frame, FrameStore
from storage.repositories import budget, experiments, tasks

HZ = 60.0


def scene(t: int, cam: int, size: int) -> np.ndarray:
    """A camera picture with smooth shading, texture and two moving blocks (compresses like a render)."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    img = np.stack([60 + 0.5 * x + 20 * cam, 80 + 0.4 * y, 100 + 10 * np.sin((x + y + t) / 9.0)], axis=-1)
    for k, colour in enumerate(((200, 40, 40), (40, 160, 220))):
        cx = int((size / 3) + (size / 4) * np.sin(t / (40.0 + 13 * k) + k))
        cy = int((size / 2) + (size / 5) * np.cos(t / (50.0 + 7 * k)))
        img[max(0, cy - 14):cy + 14, max(0, cx - 14):cx + 14] = colour
    return np.clip(img, 0, 255).astype(np.uint8)


def record(root: Path, episodes: int, frames: int, size: int) -> tuple[Database, FrameStore, int, list[int]]:
    url = f"sqlite:///{root / 'rac.db'}"
    migrate.upgrade(url)
    db = Database(url)
    store = FrameStore(root / "frames")
    rng = np.random.default_rng(0)
    with db.session() as s:
        task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
        exp_id = experiments.create_experiment(s, name="bench", task_id=task.id, protocol=Protocol.RAC,
                                               round_budget=10**9, num_rounds=1).id
        round_id = budget.open_round(s, exp_id).id
    ids = []
    for e in range(episodes):
        with db.session() as s:
            episode_id = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO, seed=e).id
        with store.open_writer(episode_id) as writer:
            for i in range(frames):
                cams = {c: scene(i + 1000 * e, k, size) for k, c in enumerate(CAMERA_NAMES)} if i % 4 == 0 else {}
                writer.append(Frame(
                    frame_index=i, t_wall=1.7e9 + i / HZ, t_sim=i / HZ,
                    state=rng.standard_normal(40).astype(np.float32), action=rng.standard_normal(14).astype(np.float32),
                    actor=Actor.HUMAN, segment=SegmentKind.DEMO, subtask=i * 3 // frames, progress=i * 3 // frames,
                    phase="demo", clutch=True, privileged=rng.standard_normal(28).astype(np.float32),
                    cameras=cams, camera_times={c: i / HZ for c in cams}))
        with db.session() as s:
            budget.finish_episode(s, episode_id, outcome=Outcome.SUCCESS, progress=3, length=frames,
                                  human_frames=frames, intervened=False)
        ids.append(episode_id)
    return db, store, exp_id, ids


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="demo episodes to record")
    parser.add_argument("--frames", type=int, default=600, help="frames per episode (60 Hz)")
    parser.add_argument("--size", type=int, default=224, help="camera image side (pixels)")
    parser.add_argument("--codec", action="append", choices=["h264", "av1"], help="video codec(s) to export with")
    args = parser.parse_args()
    codecs = args.codec or ["h264"]

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        db, store, exp_id, ids = record(root, args.episodes, args.frames, args.size)
        total = args.episodes * args.frames
        print(f"{args.episodes} episodes x {args.frames} frames, 3 cameras {args.size}x{args.size} at 15 Hz")
        started = time.perf_counter()
        for episode_id in ids:
            reader = store.reader(episode_id)
            for i in range(len(reader)):
                reader.frame(i)
        read_s = time.perf_counter() - started
        read_fps = total / read_s
        print(f"[1] read from the frame store (JPEGs decoded)   {read_fps:8.0f} frames/s  ({read_s:.2f} s)")
        exporter = LeRobotExporter(db, store, control_hz=HZ)
        for codec in codecs:
            summary = exporter.export(exp_id, root / f"export-{codec}", codec=codec)  # type: ignore[arg-type]
            print(f"[2] export lerobot v3.0, {codec:<4}                   {summary.frames_per_s:8.0f} frames/s  "
                  f"({summary.seconds:.2f} s, {summary.frames_per_s / read_fps:.2f}x reading, "
                  f"{summary.bytes / 1e6:.1f} MB, {summary.bytes / summary.frames / 1e3:.1f} kB/frame)")
        db.dispose()


if __name__ == "__main__":
    main()
