"""`rac serve` as a real process: migrates an empty data dir, serves /api/v1/health and /docs."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import httpx
import pytest

from tests.server.conftest import ADMIN_TOKEN
from tests.waiting import wait_for

START_TIMEOUT_S = 60.0  # how long the server may take to come up on a busy CI machine


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rac(*args: str) -> list[str]:
    return [sys.executable, "-c", "from rac_app.cli import app; app()", *args]


@pytest.mark.slow
def _health(proc: subprocess.Popen, base: str) -> httpx.Response | None:
    """The health answer, or None while the server is not listening yet (it must not have exited)."""
    assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else "server exited"
    try:
        return httpx.get(f"{base}/api/v1/health", timeout=2)
    except httpx.TransportError:
        return None


def test_rac_serve_runs_a_live_uvicorn(tmp_path):
    port = _free_port()
    env = {
        **os.environ,
        "RAC_DATA_DIR": str(tmp_path / "data"),
        "RAC_ADMIN_TOKEN": ADMIN_TOKEN,
        "RAC_HOST": "127.0.0.1",
        "RAC_PORT": str(port),
        "RAC_VISER_PORT": str(_free_port()),  # not the default 8080, which a `make run` (or a test beside) may hold
    }
    env.pop("RAC_DATABASE_URL", None)
    proc = subprocess.Popen(_rac("serve"), env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        health = wait_for(lambda: _health(proc, base), lambda r: r is not None, START_TIMEOUT_S,
                          "server did not come up", 0.2)
        assert health.status_code == 200 and health.json()["status"] == "ok"
        assert health.json()["database"] == "sqlite"
        assert (tmp_path / "data" / "rac.db").exists()
        docs = httpx.get(f"{base}/docs", timeout=5)
        assert docs.status_code == 200 and "swagger" in docs.text.lower()
        assert httpx.get(f"{base}/api/v1/tasks", timeout=5).status_code == 401
        headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
        created = httpx.post(
            f"{base}/api/v1/tasks", json={"name": "live", "subtasks": ["a", "b"]}, headers=headers, timeout=5
        )
        assert created.status_code == 201
        assert httpx.get(f"{base}/api/v1/tasks", headers=headers, timeout=5).json()["total"] == 1
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0


def test_serve_refuses_a_public_host_with_the_default_token(tmp_path):
    env = {**os.environ, "RAC_DATA_DIR": str(tmp_path / "data"), "RAC_HOST": "0.0.0.0"}
    env.pop("RAC_ADMIN_TOKEN", None)
    done = subprocess.run(_rac("serve"), env=env, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "RAC_ADMIN_TOKEN" in done.stderr and "not a loopback address" in done.stderr
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "data" / "rac.db").exists()
