"""No bearer token in the server's log: a whole session against `rac serve`, its log scanned.

The session does what clients do: REST calls with the header, both websockets with the
subprotocol offer (what the /vr page sends) and with the header, the /vr page itself, and what
old or careless clients still do: the token in the URL (``?token=``) of a websocket and of a REST
call, and an unknown token. uvicorn logs every one of them at its default level (info); none
of the tokens may appear in that log. The same session, with the console, the supervisor page
and the /vr page in a browser besides, is ``tests/webui/test_no_token_in_logs_browser.py``.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from tests.server.api.test_live_server import START_TIMEOUT_S, _free_port, _health, _rac
from tests.waiting import wait_for

pytestmark = pytest.mark.slow


def teleop_message(seq: int) -> str:
    hand = {"pose": {"position": [0.2, 1.0, -0.3], "quaternion": [0.0, 0.0, 0.0, 1.0]},
            "buttons": {"grip": False, "trigger": 0.0, "a_x": False, "b_y": False}}
    return json.dumps({"type": "teleop", "seq": seq, "t_client": 1.0 + seq, "left": hand, "right": hand})


class Serve:
    """`rac serve` in a process of its own with a fresh admin token, its log in a file; ``stop``
    ends it as Ctrl-C does and returns the log."""

    def __init__(self, tmp_path: Path) -> None:
        self.port, self.viser_port = _free_port(), _free_port()
        self.admin = "scan-admin-" + secrets.token_hex(12)
        env = {**os.environ, "RAC_DATA_DIR": str(tmp_path / "data"), "RAC_ADMIN_TOKEN": self.admin,
               "RAC_HOST": "127.0.0.1", "RAC_PORT": str(self.port), "RAC_VISER_PORT": str(self.viser_port)}
        env.pop("RAC_DATABASE_URL", None)
        self.log_path = tmp_path / "server.log"
        self.base, self.ws_base = f"http://127.0.0.1:{self.port}", f"ws://127.0.0.1:{self.port}"
        with self.log_path.open("wb") as log:
            self.proc = subprocess.Popen(_rac("serve"), env=env, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_for(lambda: _health(self.proc, self.base), lambda r: r is not None, START_TIMEOUT_S,
                     "server did not come up", 0.2)
        except BaseException:
            self.stop()
            raise

    @property
    def console_url(self) -> str:
        return f"http://127.0.0.1:{self.viser_port}"

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.log_path.read_text(errors="replace")


@dataclass
class Session:
    """What a session signed in with: the tokens (by whose they are) and ana's station."""

    tokens: dict[str, str]
    station: int


def api_and_socket_session(serve: Serve) -> Session:
    """REST with the header, both sockets by the subprotocol (the /vr page's way) and the header,
    the /vr page's files, and what careless clients do: tokens in URLs, a wrong user, an unknown token."""
    base, ws_base = serve.base, serve.ws_base
    api = httpx.Client(base_url=f"{base}/api/v1", headers={"Authorization": f"Bearer {serve.admin}"}, timeout=10)
    ana = api.post("/users", json={"name": "ana", "role": "operator"}).json()["id"]
    bob = api.post("/users", json={"name": "bob", "role": "operator"}).json()["id"]
    op = api.post(f"/users/{ana}/tokens", json={"name": "headset"}).json()["token"]
    other = api.post(f"/users/{bob}/tokens").json()["token"]
    unknown = "rac_" + secrets.token_urlsafe(32)
    station = wait_for(lambda: api.get("/stations").json()["items"], bool, 30, "the sim station")[0]["id"]
    assert api.put(f"/stations/{station}/operator", json={"user_id": ana}).status_code == 200

    as_op = {"Authorization": f"Bearer {op}"}
    assert httpx.get(f"{base}/api/v1/users/me", headers=as_op, timeout=10).json()["name"] == "ana"
    assert httpx.get(f"{base}/api/v1/stations/{station}/state", headers=as_op, timeout=10).status_code == 200
    # a careless REST client: the token in the URL (the API ignores it; the log must too)
    assert httpx.get(f"{base}/api/v1/users/me?token={other}", timeout=10).status_code == 401
    page = httpx.get(f"{base}/vr?station={station}", timeout=10)
    script = httpx.get(f"{base}/vr/vr.js", timeout=10)
    assert page.status_code == 200 and script.status_code == 200
    assert '"rac.token." + token' in script.text and "?token=" not in script.text

    # what the /vr page does: the token in the subprotocol offer, "rac.v1" echoed alone
    protocols = ["rac.v1", f"rac.token.{op}"]
    with connect(f"{ws_base}/ws/station/{station}", subprotocols=protocols, open_timeout=10) as ws:
        assert ws.subprotocol == "rac.v1"
        assert json.loads(ws.recv(timeout=10))["type"] == "state"
    with connect(f"{ws_base}/ws/teleop/{station}", subprotocols=protocols, open_timeout=10) as ws:
        assert ws.subprotocol == "rac.v1"
        ws.send(teleop_message(1))
        assert json.loads(ws.recv(timeout=10))["type"] == "ack"
    # another client: the header
    with connect(f"{ws_base}/ws/teleop/{station}", additional_headers=as_op, open_timeout=10) as ws:
        ws.send(teleop_message(1))
        assert json.loads(ws.recv(timeout=10))["type"] == "ack"
    # an old client: the token in the URL still works, and is blanked in the log
    with connect(f"{ws_base}/ws/station/{station}?token={op}", open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "state"
    # refused ones: bob's token on ana's station, an unknown token
    for url, status in ((f"{ws_base}/ws/teleop/{station}?token={other}", 403),
                        (f"{ws_base}/ws/station/{station}?token={unknown}", 401)):
        with connect(url, open_timeout=10) as ws:
            assert json.loads(ws.recv(timeout=10))["status"] == status
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=10)
    with connect(f"{ws_base}/ws/teleop/{station}", subprotocols=["rac.v1", f"rac.token.{unknown}"],
                 open_timeout=10) as ws:
        assert json.loads(ws.recv(timeout=10))["status"] == 401
    return Session({"admin": serve.admin, "ana's": op, "bob's": other, "the unknown": unknown}, station)


def assert_no_token_in(log: str, session: Session) -> None:
    """None of ``session``'s tokens in ``log``, which holds the lines that used to carry them."""
    # the log is uvicorn's, at info: it holds the lines that used to carry the tokens
    assert f'"WebSocket /ws/teleop/{session.station}' in log and "[accepted]" in log, log[-3000:]
    assert "token=<redacted>" in log, log[-3000:]
    for name, token in session.tokens.items():
        lines = [line for line in log.splitlines() if token in line]
        assert not lines, f"{name} token is in the server log: {lines[:3]}"


def test_a_whole_session_leaves_no_token_in_the_server_log(tmp_path):
    serve = Serve(tmp_path)
    try:
        session = api_and_socket_session(serve)
    finally:
        log = serve.stop()
    assert_no_token_in(log, session)


def test_an_access_line_keeps_its_fields_and_loses_its_token():
    import logging

    from uvicorn.logging import AccessFormatter

    from server.api.log_redaction import TokenRedaction

    token = "rac_" + secrets.token_urlsafe(32)
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
                               ("127.0.0.1:5", "GET", f"/api/v1/health?x=1&token={token}", "1.1", 200), None)
    assert TokenRedaction().filter(record)
    line = AccessFormatter("%(client_addr)s %(request_line)s %(status_code)s", use_colors=False).format(record)
    assert line == "127.0.0.1:5 GET /api/v1/health?x=1&token=<redacted> HTTP/1.1 200 OK"


def test_the_handshake_names_the_token_and_the_subprotocol_to_echo():
    from server.api.auth import websocket_credentials

    offered = websocket_credentials({"sec-websocket-protocol": "rac.v1, rac.token.T1"}, {"token": "T3"})
    assert (offered.token, offered.subprotocol, offered.via) == ("T1", "rac.v1", "subprotocol")
    header = websocket_credentials({"authorization": "Bearer T2"}, {})
    assert (header.token, header.subprotocol, header.via) == ("T2", None, "header")
    assert websocket_credentials({}, {"token": "T3"}).via == "query"
    assert websocket_credentials({"sec-websocket-protocol": "rac.v1"}, {}).token == ""


def test_a_traceback_quoting_a_token_is_redacted_too(caplog):
    import logging

    from server.api.log_redaction import install_token_redaction

    install_token_redaction()
    token = "rac_" + secrets.token_urlsafe(32)
    with caplog.at_level(logging.ERROR, logger="uvicorn.error"):
        try:
            raise ValueError(f"bad url /ws/teleop/1?token={token}")
        except ValueError:
            logging.getLogger("uvicorn.error").exception("Exception in ASGI application")
    assert "Exception in ASGI application" in caplog.text and "ValueError: bad url" in caplog.text
    assert token not in caplog.text and "token=<redacted>" in caplog.text
