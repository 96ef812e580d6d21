"""Bearer-token authentication and role checks.

Tokens are random strings shown once; the database keeps only their SHA-256 hex digest.
The bootstrap admin token from ``Settings.admin_token`` is accepted as an admin so a fresh
install can create its first users. Roles are ordered operator < supervisor < admin.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass

from fastapi import HTTPException, status

from rac_core.errors import PermissionDenied
from rac_core.vocabulary import ROLE_RANK, Role
from storage.db import Session
from storage.repositories import stations as stations_repo
from storage.repositories import users as users_repo

TOKEN_PREFIX = "rac_"  # makes tokens recognisable in logs and secret scanners
TOKEN_BYTES = 32  # random bytes per token (256 bits)
BOOTSTRAP_NAME = "bootstrap-admin"  # the name the bootstrap admin token acts under
WS_SUBPROTOCOL = "rac.v1"  # the websocket subprotocol the server accepts (and echoes back)
WS_TOKEN_PROTOCOL = "rac.token."  # offered beside it, this subprotocol carries the token; never echoed


@dataclass(frozen=True)
class Principal:
    """Who is calling: a user (``user_id``) or the bootstrap admin (``user_id`` None)."""

    user_id: int | None
    name: str
    role: Role

    def has_role(self, role: Role) -> bool:
        """True when this principal's role ranks at least ``role``."""
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def may_drive(session: Session, principal: Principal, station_id: int) -> bool:
    """Who may drive a station (start episodes, send events, teleoperate): a supervisor or an admin
    any station, an operator only the one assigned to them. The API's routes and sockets and the
    console's station list all ask this."""
    return principal.has_role(Role.SUPERVISOR) or stations_repo.is_station_operator(
        session, station_id, principal.user_id)


def new_token() -> str:
    """A fresh random token (plaintext; show it once, store only ``hash_token``)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(TOKEN_BYTES)


def hash_token(token: str) -> str:
    """SHA-256 hex digest of a token, the only form that is stored."""
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


def is_bootstrap_token(token: str, admin_token: str) -> bool:
    """Constant-time comparison with the configured bootstrap admin token."""
    return hmac.compare_digest(hash_token(token), hash_token(admin_token))


def principal_for_token(
    token: str, admin_token: str, session_scope: Callable[[], AbstractContextManager[Session]], *, touch: bool = False
) -> Principal | None:
    """Who a bearer token acts as: the bootstrap admin, the active user holding it, or None.

    The one place a token becomes a principal (the API, the websockets, the console's sign-in).
    None for an empty, unknown or revoked token and for a deactivated user's. ``session_scope``
    opens the transaction the lookup runs in (``Database.session``; the bootstrap token needs
    none); ``touch`` records the use on the token row (the API does, at most once a minute).
    """
    if not token:
        return None
    if is_bootstrap_token(token, admin_token):
        return Principal(user_id=None, name=BOOTSTRAP_NAME, role=Role.ADMIN)
    with session_scope() as session:
        row = users_repo.find_active_token(session, hash_token(token))
        if row is None:
            return None
        if touch:
            users_repo.touch_token(session, row)
        return Principal(user_id=row.user.id, name=row.user.name, role=row.user.role)


@dataclass(frozen=True)
class WebSocketCredentials:
    """The token a websocket handshake carried, and the subprotocol to accept it with."""

    token: str  # "" when the handshake carried none
    subprotocol: str | None  # WS_SUBPROTOCOL when the client offered it, else None
    via: str  # "subprotocol", "header", "query" or "" (none): how the token came


def websocket_credentials(headers: Mapping[str, str], query: Mapping[str, str]) -> WebSocketCredentials:
    """The bearer token of a websocket handshake, from (first found):

    1. the ``Sec-WebSocket-Protocol`` offer ``rac.v1, rac.token.<T>`` (what a browser can send:
       ``new WebSocket(url, ["rac.v1", "rac.token." + token])``); the server echoes ``rac.v1``
       only, so the token is in no answer either;
    2. an ``Authorization: Bearer <T>`` header (other clients);
    3. the URL's ``?token=<T>``, for old clients only: ``server.api.log_redaction`` blanks it in the
       logs, but a URL also ends up in proxies' logs and browser histories.

    No access log prints the first two.
    """
    offered = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
    subprotocol = WS_SUBPROTOCOL if WS_SUBPROTOCOL in offered else None
    for protocol in offered:
        if protocol.startswith(WS_TOKEN_PROTOCOL) and len(protocol) > len(WS_TOKEN_PROTOCOL):
            return WebSocketCredentials(protocol[len(WS_TOKEN_PROTOCOL):], subprotocol, "subprotocol")
    auth = headers.get("authorization", "")
    if auth[:7].lower() == "bearer " and auth[7:].strip():
        return WebSocketCredentials(auth[7:].strip(), subprotocol, "header")
    token = query.get("token") or ""
    return WebSocketCredentials(token, subprotocol, "query" if token else "")


def unauthorized(message: str) -> HTTPException:
    """A 401 that tells the client to send a bearer token."""
    return HTTPException(
        status_code=status.HTTP_401_UNAUTHORIZED, detail=message, headers={"WWW-Authenticate": "Bearer"}
    )


def require_role(principal: Principal, role: Role, action: str) -> None:
    """PermissionDenied unless ``principal`` ranks at least ``role``."""
    if not principal.has_role(role):
        raise PermissionDenied(
            f"{action} needs the {role.value} role; {principal.name} is {principal.role.value}",
            required=role.value,
            role=principal.role.value,
        )
