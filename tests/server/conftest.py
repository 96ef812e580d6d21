"""Fixtures of the API tests: an app on a migrated database, callers of every role, and a
``World`` that builds test data through the same repository functions the app uses."""

from __future__ import annotations

import copy
import itertools
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import anyio
import httpx
import numpy as np
import pytest
from fastapi import FastAPI

from rac_core.vocabulary import Actor, EpisodeMode, Outcome, Protocol, Role, SegmentKind
from server.api.app import create_app
from server.api.auth import hash_token, new_token
from server.settings import Settings
from storage.db import Database
from storage.framestore import Frame, FrameStore
from storage.repositories import budget, checkpoints, evaluations, experiments, jobs, segments, stations, tasks, users

ADMIN_TOKEN = "test-bootstrap-admin-token"  # the bootstrap admin token of the test apps
API = "/api/v1"


def make_settings(data_dir, database_url: str) -> Settings:
    """Settings of a test app: its own data dir and database, a known bootstrap token."""
    return Settings(data_dir=data_dir, database_url=database_url, admin_token=ADMIN_TOKEN)


class Api:
    """A synchronous caller of the app through httpx's ASGI transport (no network)."""

    def __init__(self, app: FastAPI, token: str | None = None) -> None:
        self.app = app
        self.token = token

    def as_(self, token: str | None) -> Api:
        """The same app, called with another token (None: no Authorization header)."""
        return Api(self.app, token)

    def request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        headers = dict(kwargs.pop("headers", {}) or {})
        if self.token is not None:
            headers.setdefault("Authorization", f"Bearer {self.token}")

        async def go() -> httpx.Response:
            transport = httpx.ASGITransport(app=self.app)
            async with httpx.AsyncClient(transport=transport, base_url="http://testserver") as client:
                response = await client.request(method, API + path, headers=headers, **kwargs)
                await response.aread()
                return response

        return anyio.run(go)

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return self.request("GET", path, **kw)

    def post(self, path: str, **kw: Any) -> httpx.Response:
        return self.request("POST", path, **kw)

    def patch(self, path: str, **kw: Any) -> httpx.Response:
        return self.request("PATCH", path, **kw)

    def put(self, path: str, **kw: Any) -> httpx.Response:
        return self.request("PUT", path, **kw)

    def delete(self, path: str, **kw: Any) -> httpx.Response:
        return self.request("DELETE", path, **kw)


@dataclass
class World:
    """Builds tasks, experiments, rounds, episodes ... with the repositories, each with a unique name."""

    db: Database
    operator_id: int
    counter: itertools.count = field(default_factory=lambda: itertools.count(1))

    def _n(self) -> int:
        return next(self.counter)

    def task(self, subtasks: tuple[str, ...] = ("reach", "grasp", "place")) -> int:
        with self.db.session() as s:
            return tasks.create_task(s, name=f"task-{self._n()}", subtasks=list(subtasks)).id

    def experiment(self, *, protocol: Protocol = Protocol.RAC, round_budget: int = 1000, num_rounds: int = 3) -> int:
        task_id = self.task()
        with self.db.session() as s:
            return experiments.create_experiment(
                s,
                name=f"exp-{self._n()}",
                task_id=task_id,
                protocol=protocol,
                round_budget=round_budget,
                num_rounds=num_rounds,
            ).id

    def collecting_round(self, experiment_id: int | None = None, *, index: int = 0) -> int:
        """A collecting round with the given index (earlier rounds opened and closed)."""
        exp_id = experiment_id if experiment_id is not None else self.experiment()
        with self.db.session() as s:
            rnd = budget.open_round(s, exp_id)
            while rnd.index < index:
                budget.close_round(s, rnd.id)
                rnd = budget.open_round(s, exp_id)
            return rnd.id

    def station(self, *, operator_id: int | None = None) -> int:
        with self.db.session() as s:
            st = stations.create_station(s, name=f"station-{self._n()}")
            if operator_id is not None:
                stations.assign_operator(s, st.id, operator_id)
            return st.id

    def episode(
        self,
        *,
        round_id: int | None = None,
        station_id: int | None = None,
        finished: bool = True,
        length: int = 100,
        human_frames: int = 40,
        outcome: Outcome = Outcome.SUCCESS,
    ) -> int:
        """An intervention episode of round 1, on a station the operator is assigned to by default."""
        rid = round_id if round_id is not None else self.collecting_round(index=1)
        sid = station_id if station_id is not None else self.station(operator_id=self.operator_id)
        with self.db.session() as s:
            ep = budget.start_episode(s, rid, mode=EpisodeMode.INTERVENTION, station_id=sid, seed=7)
            if finished:
                budget.finish_episode(
                    s,
                    ep.id,
                    outcome=outcome,
                    progress=3 if outcome == Outcome.SUCCESS else 1,
                    length=length,
                    human_frames=human_frames,
                    intervened=human_frames > 0,
                )
            return ep.id

    def segment(self, episode_id: int | None = None, *, first: int = 0, last: int = 9) -> int:
        eid = episode_id if episode_id is not None else self.episode()
        with self.db.session() as s:
            return segments.create_segment(
                s, eid, kind=SegmentKind.RECOVERY, first_frame=first, last_frame=last
            ).id

    def checkpoint(self, experiment_id: int | None = None) -> int:
        exp_id = experiment_id if experiment_id is not None else self.experiment()
        with self.db.session() as s:
            return checkpoints.create_checkpoint(s, experiment_id=exp_id, path=f"artifacts/ckpt-{self._n()}.pt").id

    def job(self, experiment_id: int | None = None) -> int:
        exp_id = experiment_id if experiment_id is not None else self.experiment()
        with self.db.session() as s:
            return jobs.enqueue_job(s, experiment_id=exp_id, config={"steps": 10}).id

    def evaluation(self, *, trials: int = 3) -> int:
        ckpt = self.checkpoint()
        with self.db.session() as s:
            ev = evaluations.create_evaluation(s, checkpoint_id=ckpt, num_trials=trials, seed=100)
            for i in range(trials):
                evaluations.add_trial(s, ev.id, seed=100 + i, progress=i, success=i == 2, length=50 + i, recoveries=i)
            return ev.id

    def frames(self, store: FrameStore, episode_id: int, *, n: int = 5) -> None:
        """Record ``n`` frames (state, action, an overhead image on even frames) for an episode."""
        rng = np.random.default_rng(episode_id)
        with store.open_writer(episode_id) as writer:
            for i in range(n):
                cams = {"overhead": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)} if i % 2 == 0 else {}
                writer.append(
                    Frame(
                        frame_index=i,
                        t_wall=1000.0 + i / 60,
                        t_sim=i / 60,
                        state=rng.standard_normal(40).astype(np.float32),
                        action=rng.standard_normal(14).astype(np.float32),
                        actor=Actor.HUMAN if i >= 2 else Actor.POLICY,
                        segment=SegmentKind.RECOVERY if i >= 2 else SegmentKind.POLICY,
                        cameras=cams,
                    )
                )

    def user(self, role: Role = Role.OPERATOR) -> int:
        with self.db.session() as s:
            return users.create_user(s, name=f"user-{self._n()}", role=role).id

    def token(self, user_id: int) -> tuple[int, str]:
        token = new_token()
        with self.db.session() as s:
            return users.create_token(s, user_id, token_hash=hash_token(token), name="test").id, token


@dataclass(frozen=True)
class Callers:
    """Tokens of one user per role, plus the bootstrap admin token."""

    tokens: dict[str, str | None]  # "none", "bad", "operator", "supervisor", "admin", "bootstrap"
    user_ids: dict[str, int]


ROLE_NAMES = ("operator", "supervisor", "admin")


def make_callers(db: Database) -> Callers:
    tokens: dict[str, str | None] = {"none": None, "bad": "rac_not-a-real-token", "bootstrap": ADMIN_TOKEN}
    ids: dict[str, int] = {}
    with db.session() as s:
        for name in ROLE_NAMES:
            user = users.create_user(s, name=f"the-{name}", role=Role(name))
            token = new_token()
            users.create_token(s, user.id, token_hash=hash_token(token), name="tests")
            tokens[name], ids[name] = token, user.id
    return Callers(tokens=tokens, user_ids=ids)


@pytest.fixture
def app(tmp_path, sqlite_url) -> Iterator[FastAPI]:
    """The API app on a migrated SQLite database, with a frame store under ``tmp_path``."""
    application = create_app(make_settings(tmp_path / "data", sqlite_url))
    try:
        yield application
    finally:
        application.state.db.dispose()


@pytest.fixture(scope="session")
def _published_openapi(tmp_path_factory, migrated_sqlite_template) -> dict[str, Any]:
    """The OpenAPI document of a test app, built once per session.

    FastAPI builds it from the app's routes and models alone (no setting enters it), so every app
    the ``app`` fixture creates publishes this same document; building it takes about 0.3 s.
    """
    root = tmp_path_factory.mktemp("openapi-app")
    path = root / "rac.db"
    shutil.copyfile(migrated_sqlite_template, path)
    application = create_app(make_settings(root / "data", f"sqlite:///{path}"))
    try:
        return application.openapi()
    finally:
        application.state.db.dispose()


@pytest.fixture
def openapi_doc(_published_openapi) -> dict[str, Any]:
    """What ``app.openapi()`` returns for the ``app`` fixture's app (a copy: a test may edit it)."""
    return copy.deepcopy(_published_openapi)


@pytest.fixture
def api_db(app) -> Database:
    """The app's own Database handle."""
    return app.state.db


@pytest.fixture
def callers(api_db) -> Callers:
    return make_callers(api_db)


@pytest.fixture
def world(api_db, callers) -> World:
    return World(api_db, operator_id=callers.user_ids["operator"])


@pytest.fixture
def api(app) -> Api:
    """Caller without a token; use ``api.as_(token)``."""
    return Api(app)


@pytest.fixture
def operator(api, callers) -> Api:
    return api.as_(callers.tokens["operator"])


@pytest.fixture
def supervisor(api, callers) -> Api:
    return api.as_(callers.tokens["supervisor"])


@pytest.fixture
def admin(api, callers) -> Api:
    return api.as_(callers.tokens["admin"])



@pytest.fixture
def rac_cli(tmp_path, sqlite_url, monkeypatch):
    """Run ``rac`` commands (typer's CliRunner) against this test's SQLite DB and ``tmp_path/data``.

    ``invoke(args, terminal=True)`` makes rich draw progress bars as on a terminal. The settings
    cache is cleared around each call, so no earlier test's settings leak in.
    """
    from typer.testing import CliRunner

    from server import settings as settings_module
    from rac_app.cli import app as rac

    monkeypatch.setenv("RAC_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("RAC_DATABASE_URL", sqlite_url)

    def invoke(args, *, terminal: bool = False):
        if terminal:
            monkeypatch.setenv("TTY_COMPATIBLE", "1")
            monkeypatch.setenv("COLUMNS", "120")
        else:
            for name in ("TTY_COMPATIBLE", "FORCE_COLOR"):
                monkeypatch.delenv(name, raising=False)
        settings_module.get_settings.cache_clear()
        try:
            return CliRunner().invoke(rac, [str(a) for a in args])
        finally:
            settings_module.get_settings.cache_clear()

    return invoke
