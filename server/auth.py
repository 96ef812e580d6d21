"""Bearer-token authentication and role checks.

Tokens are random strings shown once; the database keeps only their SHA-256 hex digest.
The bootstrap admin token from ``Settings.admin_token`` is accepted as an admin so a fresh
install can create its first users. Roles are ordered operator < supervisor < admin.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass

from fastapi import HTTPException, status

from rac_core.errors import PermissionDenied
from rac_core.vocabulary import ROLE_RANK, Role
from storage.db import Session
from storage.repositories import users as users_repo

TOKEN_PREFIX = "rac_"  # makes tokens recognisable in logs and secret scanners
TOKEN_BYTES = 32  # random bytes per token (256 bits)
BOOTSTRAP_NAME = "bootstrap-admin"  # the name the bootstrap admin token acts under


@dataclass(frozen=True)
class Principal:
    """Who is calling: a user (``user_id``) or the bootstrap admin (``user_id`` None)."""

    user_id: int | None
    name: str
    role: Role

    def has_role(self, role: Role) -> bool:
        """True when this principal's role ranks at least ``role``."""
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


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
