"""A station-like recorder for the crash test, meant to be SIGKILLed at a random moment.

It starts an episode in the database, streams frames with three small JPEG cameras
into the frame store and writes segment rows as it goes. It prints ``episode <id>``
once the episode exists and ``committed <n>`` each time the frame store reports frames
durably committed, flushing stdout so the parent sees each line before any kill.

Usage: python _crash_writer.py DB_URL FRAMES_DIR ROUND_ID CHUNK_SIZE
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from rac_core.vocabulary import Actor, EpisodeMode, LabeledBy, SegmentKind
from storage.framestore import CAMERA_NAMES, Frame, FrameStore
from storage.db import Database
from storage.models import Segment
from storage.repositories import budget

STATE_DIM = 40
IMAGE_SIZE = 24  # pixels; small so a kill lands in any phase, not mostly in JPEG encoding
SEGMENT_EVERY = 10  # frames between segment rows written to the database


def camera_level(i: int, cam: int) -> int:
    """The grey level camera ``cam`` shows at frame ``i`` (so a reader can check what it got)."""
    return (17 * i + 80 * cam) % 200 + 20


def expected_frame(i: int) -> Frame:
    """Frame ``i`` exactly as this writer produces it."""
    cameras = {
        name: np.full((IMAGE_SIZE, IMAGE_SIZE, 3), camera_level(i, c), np.uint8) for c, name in enumerate(CAMERA_NAMES)
    }
    return Frame(
        frame_index=i,
        t_wall=1_700_000_000.0 + i / 60,
        t_sim=i / 60,
        state=np.full(STATE_DIM, i, np.float32),
        action=np.full(14, -i, np.float32),
        actor=Actor.HUMAN,
        segment=SegmentKind.DEMO,
        subtask=i // 100,
        cameras=cameras,
        camera_times={name: 1_700_000_000.0 + i / 60 for name in CAMERA_NAMES},
    )


def main(db_url: str, frames_dir: str, round_id: int, chunk_size: int) -> None:
    db = Database(db_url)
    with db.session() as session:
        episode_id = budget.start_episode(session, round_id, mode=EpisodeMode.DEMO).id
    print(f"episode {episode_id}", flush=True)
    store = FrameStore(Path(frames_dir), chunk_size=chunk_size)
    writer = store.open_writer(episode_id, on_commit=lambda n: print(f"committed {n}", flush=True))
    i = 0
    while True:  # runs until killed
        writer.append(expected_frame(i))
        i += 1
        if i % SEGMENT_EVERY == 0:
            with db.session() as session:
                session.add(
                    Segment(
                        episode_id=episode_id,
                        kind=SegmentKind.DEMO,
                        first_frame=i - SEGMENT_EVERY,
                        last_frame=i - 1,
                        labeled_by=LabeledBy.OPERATOR,
                    )
                )
        time.sleep(0.001)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
