"""A station-like recorder for the crash test, meant to be SIGKILLed at a random moment.

It starts an episode in the database, streams frames with three small JPEG cameras
into the frame store and writes segment rows as it goes. It prints ``episode <id>``
once the episode exists and ``committed <n>`` each time the frame store reports frames
durably committed, flushing stdout so the parent sees each line before any kill.

Usage: python _crash_writer.py DB_URL FRAMES_DIR ROUND_ID CHUNK_SIZE (one writer), or
``python _crash_writer.py --fork-server``: a process that imports all this once and then, for
each line of stdin (a JSON list: DB_URL, FRAMES_DIR, ROUND_ID, CHUNK_SIZE, OUT_FILE), forks a
writer whose stdout is ``OUT_FILE``, printing ``pid <pid>`` and, once that writer is gone,
``exited <pid> <status>`` (``os.waitpid``'s). The crash test kills 20 writers: forking them
from one process spares each the second of imports a fresh interpreter takes.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
import traceback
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


def _forked_writer(db_url: str, frames_dir: str, round_id: int, chunk_size: int, out_file: str) -> None:
    """In the forked child: stdout into ``out_file``, then ``main`` until killed; never returns."""
    try:
        fd = os.open(out_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.close(fd)
        sys.stdout = open(1, "w", closefd=False)  # a new writer object: none of its locks held by a server thread
        main(db_url, frames_dir, round_id, chunk_size)
    except BaseException:
        traceback.print_exc()  # to the server's stderr, which the test shows
    finally:
        sys.stderr.flush()
        os._exit(1)  # a writer runs until killed: anything else is a failure, and never the server's loop


def fork_server() -> None:
    """Fork one writer per stdin line; report each one's pid and, once it is gone, its exit status."""
    lock = threading.Lock()

    def say(line: str) -> None:
        with lock:
            print(line, flush=True)

    def reap(pid: int) -> None:
        _, status = os.waitpid(pid, 0)
        say(f"exited {pid} {status}")

    for line in sys.stdin:
        db_url, frames_dir, round_id, chunk_size, out_file = json.loads(line)
        sys.stdout.flush()
        pid = os.fork()
        if pid == 0:
            _forked_writer(db_url, frames_dir, int(round_id), int(chunk_size), out_file)
        say(f"pid {pid}")
        threading.Thread(target=reap, args=(pid,), daemon=True).start()


if __name__ == "__main__":
    if sys.argv[1:] == ["--fork-server"]:
        fork_server()
    else:
        main(sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
