"""Crash safety: a recorder process SIGKILLed at random moments loses no committed frame.

Each of the 20 writers is forked by one ``_crash_writer.py --fork-server`` process, which
imported the recorder's code once, so a kill costs no interpreter start-up.

After every kill: each frame the writer reported committed reads back exactly, without
gaps; recovery turns the episode left ``recording`` into ``incomplete`` with its
committed length; the ledger is unchanged; SQLite's integrity check passes.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rac_core.vocabulary import EpisodeMode, EpisodeStatus, Outcome, Protocol
from storage.db import Database
from storage.framestore import CAMERA_NAMES, FrameStore
from storage.models import Episode, Experiment, Task
from storage.recovery import recover
from storage.repositories import budget
from tests.waiting import wait_until

HELPER = Path(__file__).with_name("_crash_writer.py")
_spec = importlib.util.spec_from_file_location("_crash_writer", HELPER)
assert _spec is not None and _spec.loader is not None
crash_writer = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(crash_writer)

KILLS = 20
READY_TIMEOUT_S = 60.0  # how long the fork server may take to import, and a writer to start its episode (s)
MAX_KILL_DELAY_S = 0.6  # kills land uniformly within this long after the episode started (s)


class _ForkServer:
    """``_crash_writer.py --fork-server``: forks the writers, says their pids and how each ended."""

    def __init__(self, stderr_path: Path) -> None:
        with open(stderr_path, "w") as stderr:
            self.proc = subprocess.Popen([sys.executable, str(HELPER), "--fork-server"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=stderr, text=True)
        self.stderr_path = stderr_path
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.strip())

    def start(self, sqlite_url: str, frames_dir: Path, round_id: int, chunk_size: int, out: Path) -> int:
        """Fork a writer whose stdout is ``out``; its pid."""
        assert self.proc.stdin is not None
        seen = len(self.lines)
        self.proc.stdin.write(json.dumps([sqlite_url, str(frames_dir), round_id, chunk_size, str(out)]) + "\n")
        self.proc.stdin.flush()
        wait_until(lambda: any(line.startswith("pid ") for line in self.lines[seen:]) or self.proc.poll() is not None,
                   READY_TIMEOUT_S, "the fork server to fork a writer")
        assert self.proc.poll() is None, f"the fork server died: {self.stderr_path.read_text()}"
        return int(next(line for line in self.lines[seen:] if line.startswith("pid ")).split()[1])

    def exit_status(self, pid: int) -> int | None:
        """The writer's ``os.waitpid`` status once it is gone (None: still running)."""
        ended = [line for line in self.lines if line.startswith(f"exited {pid} ")]
        return int(ended[0].split()[2]) if ended else None

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)
        self._thread.join(timeout=30)


def _writer_lines(out: Path) -> list[str]:
    return out.read_text().splitlines() if out.exists() else []


def _episode_id(lines: list[str]) -> int | None:
    ids = [int(line.split()[1]) for line in lines if line.startswith("episode ")]
    return ids[0] if ids else None


def _committed(lines: list[str]) -> list[int]:
    return [int(line.split()[1]) for line in lines if line.startswith("committed ")]


def _setup(db: Database) -> tuple[int, int]:
    """A collecting round 0 with one finished, charged demo episode; returns (round id, its charge)."""
    with db.session() as s:
        task = Task(name="crash", subtasks=["a", "b"])
        s.add(task)
        s.flush()
        exp = Experiment(name="crash", task_id=task.id, protocol=Protocol.RAC, round_budget=10**9, num_rounds=1)
        s.add(exp)
        s.flush()
        rnd = budget.open_round(s, exp.id)
        done = budget.start_episode(s, rnd.id, mode=EpisodeMode.DEMO)
        budget.finish_episode(
            s, done.id, outcome=Outcome.SUCCESS, progress=2, length=321, human_frames=321, intervened=False
        )
        return rnd.id, 321


def _check_committed_frames(store: FrameStore, episode_id: int, reported: int) -> None:
    on_disk = store.committed_frames(episode_id)
    assert on_disk >= reported, f"writer reported {reported} committed, store has {on_disk}"
    if on_disk == 0:
        return
    reader = store.reader(episode_id)
    assert len(reader) == on_disk
    n = len(reader)
    np.testing.assert_array_equal(reader.column("frame_index"), np.arange(n))  # no gaps
    np.testing.assert_array_equal(reader.column("state")[:, 0], np.arange(n, dtype=np.float32))
    for i in range(n):
        want = crash_writer.expected_frame(i)
        got = reader.frame(i)
        np.testing.assert_array_equal(got.state, want.state)
        np.testing.assert_array_equal(got.action, want.action)
        assert got.camera_times == want.camera_times
        for c, name in enumerate(CAMERA_NAMES):
            image = got.cameras[name]
            assert image.shape == want.cameras[name].shape
            assert abs(float(image.mean()) - crash_writer.camera_level(i, c)) < 2


def _integrity(db_file: Path) -> str:
    conn = sqlite3.connect(db_file)
    try:
        return conn.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        conn.close()


@pytest.mark.slow
def test_sigkilled_writer_keeps_every_committed_frame(tmp_path, sqlite_url):
    db_file = Path(sqlite_url.removeprefix("sqlite:///"))
    db = Database(sqlite_url)
    frames_dir = tmp_path / "frames"
    store = FrameStore(frames_dir)
    round_id, charged = _setup(db)
    seed = int.from_bytes(os.urandom(4), "little")
    rng = random.Random(seed)
    reports: list[tuple[int, int]] = []
    server = _ForkServer(tmp_path / "fork-server.err")
    try:
        for kill in range(KILLS):
            chunk_size = rng.randint(2, 9)
            out = tmp_path / f"writer-{kill}.out"
            pid = server.start(sqlite_url, frames_dir, round_id, chunk_size, out)
            try:
                wait_until(lambda: _episode_id(_writer_lines(out)) is not None or server.exit_status(pid) is not None,
                           READY_TIMEOUT_S, "the writer to start its episode", every=0.005)
                delay = rng.uniform(0.0, MAX_KILL_DELAY_S)
                time.sleep(delay)
                assert server.exit_status(pid) is None, f"writer died by itself: {server.stderr_path.read_text()}"
                os.kill(pid, signal.SIGKILL)
            finally:
                if server.exit_status(pid) is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL)
                wait_until(lambda: server.exit_status(pid) is not None, 30, f"writer {pid} to be reaped")
            lines = _writer_lines(out)
            context = f"kill {kill} (seed {seed}, chunk {chunk_size}, delay {delay:.3f}s)"
            episode_id = _episode_id(lines)
            assert episode_id is not None, context
            committed = _committed(lines)
            assert committed == sorted(committed), context
            reported = committed[-1] if committed else 0
            reports.append((episode_id, reported))

            _check_committed_frames(store, episode_id, reported)

            results = recover(db, store)
            assert [r.episode_id for r in results] == [episode_id], context
            (result,) = results
            assert result.marked_incomplete and result.committed_frames >= reported, context
            assert not any(p.name.startswith(".tmp-") for p in store.episode_dir(episode_id).iterdir()), context
            with db.session() as s:
                row = s.get(Episode, episode_id)
                assert row is not None
                assert row.status == EpisodeStatus.INCOMPLETE and row.length == result.committed_frames, context
                assert budget.ledger_total(s, round_id) == charged, context
                assert budget.get_round(s, round_id).charged == charged, context
            # The frames recovery kept are still all there and readable.
            _check_committed_frames(store, episode_id, result.committed_frames)
            assert _integrity(db_file) == "ok", context
    finally:
        server.close()
        db.dispose()

    # The kills must have hit recordings in progress, not only start-ups.
    assert sum(1 for _, n in reports if n > 0) >= KILLS // 2, reports
    # A second recovery finds nothing left to do and changes nothing.
    db = Database(sqlite_url)
    try:
        assert recover(db, store) == []
        with db.session() as s:
            assert budget.ledger_total(s, round_id) == charged
            assert budget.recording_episode_ids(s) == []
    finally:
        db.dispose()


def test_recovery_marks_recording_episodes_incomplete_and_leaves_the_ledger(db, tmp_path):
    store = FrameStore(tmp_path / "frames", chunk_size=4)
    round_id, charged = _setup(db)
    with db.session() as s:
        crashed = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
        empty = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
        live = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
    writer = store.open_writer(crashed)
    for i in range(10):
        writer.append(crash_writer.expected_frame(i))
    writer.flush()  # 10 committed
    writer.close()
    (store.episode_dir(crashed) / ".tmp-chunk_00000010.arrow").write_bytes(b"torn")
    live_writer = store.open_writer(live)  # another station still recording
    try:
        results = {r.episode_id: r for r in recover(db, store)}
        assert set(results) == {crashed, empty, live}
        assert results[crashed].marked_incomplete and results[crashed].committed_frames == 10
        assert results[crashed].dropped_files == (".tmp-chunk_00000010.arrow",)
        assert results[empty].marked_incomplete and results[empty].committed_frames == 0
        assert not results[live].marked_incomplete
        with db.session() as s:
            assert s.get(Episode, crashed).status == EpisodeStatus.INCOMPLETE
            assert s.get(Episode, crashed).length == 10
            assert s.get(Episode, empty).status == EpisodeStatus.INCOMPLETE
            assert s.get(Episode, live).status == EpisodeStatus.RECORDING
            assert budget.ledger_total(s, round_id) == charged == budget.get_round(s, round_id).charged
        _check_committed_frames(store, crashed, 10)
    finally:
        live_writer.close()


def test_rac_db_recover_prints_a_table(sqlite_url, tmp_path):
    from typer.testing import CliRunner

    from server.cli import db as db_cli

    db = Database(sqlite_url)
    store = FrameStore(tmp_path / "frames", chunk_size=3)
    try:
        round_id, _ = _setup(db)
        with db.session() as s:
            episode_id = budget.start_episode(s, round_id, mode=EpisodeMode.DEMO).id
        with store.open_writer(episode_id) as writer:
            for i in range(7):
                writer.append(crash_writer.expected_frame(i))
        args = ["recover", "--database-url", sqlite_url, "--frames-dir", str(tmp_path / "frames")]
        result = CliRunner().invoke(db_cli.app, args)
        assert result.exit_code == 0, result.output
        assert "Recovered episodes" in result.output
        assert f"{episode_id}" in result.output and "incomplete" in result.output and "7" in result.output
        with db.session() as s:
            row = s.get(Episode, episode_id)
            assert row.status == EpisodeStatus.INCOMPLETE and row.length == 7
        again = CliRunner().invoke(db_cli.app, args)
        assert again.exit_code == 0 and "nothing to recover" in again.output
    finally:
        db.dispose()
