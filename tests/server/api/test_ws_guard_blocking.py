"""A websocket sign-in that waits for SQLite's write lock does not stall the rest of the API."""

from __future__ import annotations

import sqlite3
import threading
import time

from fastapi.testclient import TestClient

from rac_core.vocabulary import Role
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from storage.repositories import stations, users
from tests.server.conftest import make_settings

LOCK_HELD_S = 3.0  # how long another writer holds the database while the socket signs in
ANSWER_WITHIN_S = 1.0  # what a request that needs no database may take meanwhile


def test_the_api_answers_while_a_websocket_waits_for_the_database(tmp_path, sqlite_url):
    app = create_app(make_settings(tmp_path, sqlite_url))
    token = new_token()
    with app.state.db.session() as s:
        user = users.create_user(s, name="ana", role=Role.OPERATOR)
        users.create_token(s, user.id, token_hash=hash_token(token))
        station_id = stations.create_station(s, name="not-live").id
    frames: list[dict] = []
    with TestClient(app) as client:
        assert client.get("/openapi.json").status_code == 200  # built once, before the clock runs
        writer = sqlite3.connect(sqlite_url.removeprefix("sqlite:///"), isolation_level=None)
        writer.execute("BEGIN IMMEDIATE")  # another process writing: the socket's token lookup must wait

        def sign_in() -> None:
            with client.websocket_connect(f"/ws/station/{station_id}?token={token}") as ws:
                frames.append(ws.receive_json())

        socket = threading.Thread(target=sign_in)
        socket.start()
        released = time.monotonic() + LOCK_HELD_S
        slowest = 0.0
        while time.monotonic() < released:  # the whole time the lock is held, the API answers
            started = time.monotonic()
            assert client.get("/openapi.json").status_code == 200
            slowest = max(slowest, time.monotonic() - started)
        writer.execute("ROLLBACK")
        writer.close()
        socket.join(timeout=30)
    assert slowest < ANSWER_WITHIN_S, f"/openapi.json took {slowest:.1f} s while the socket waited for the lock"
    # the socket got its answer once the lock was free: this station row has no live station
    assert frames and frames[0]["type"] == "error" and frames[0]["status"] == 409, frames
