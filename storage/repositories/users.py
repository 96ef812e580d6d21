"""Users and their API tokens. Tokens are stored only as SHA-256 hashes."""

from __future__ import annotations

import datetime as dt

from sqlalchemy import and_, or_, select
from sqlalchemy.orm import Session

from rac_core.errors import AdminLockout, Conflict, InvalidInput, NotFound
from rac_core.text import check_name
from rac_core.vocabulary import Role
from storage.models import ApiToken, User, utcnow
from storage.repositories.common import Page, flush, paginate


def create_user(session: Session, *, name: str, role: Role) -> User:
    """Create an active user. Conflict if the name is taken, InvalidInput if it is no name (rac_core.text)."""
    check_name(name)
    other = session.scalar(select(User.id).where(User.name == name))
    if other is not None:
        raise Conflict(f"a user named {name!r} already exists (id {other})", user_id=other)
    user = User(name=name, role=Role(role), is_active=True)
    session.add(user)
    flush(session, f"user {name!r}")
    return user


def get_user(session: Session, user_id: int) -> User:
    """The user with this id, or NotFound."""
    user = session.get(User, user_id)
    if user is None:
        raise NotFound(f"user {user_id} does not exist", user_id=user_id)
    return user


def get_user_by_name(session: Session, name: str) -> User:
    """The user with this name, or NotFound."""
    user = session.scalar(select(User).where(User.name == name))
    if user is None:
        raise NotFound(f"user {name!r} does not exist", user_name=name)
    return user


def list_users(session: Session, *, role: Role | None = None, offset: int = 0, limit: int = 50) -> Page[User]:
    """Users by id, optionally of one role."""
    stmt = select(User).order_by(User.id)
    if role is not None:
        stmt = stmt.where(User.role == role)
    return paginate(session, stmt, offset=offset, limit=limit)


def update_user(
    session: Session,
    user_id: int,
    *,
    role: Role | None = None,
    is_active: bool | None = None,
    actor_id: int | None = None,
) -> User:
    """Change a user's role or (de)activate them; a deactivated user's tokens stop working.

    ``actor_id`` is the user asking (None for the bootstrap admin token). AdminLockout, and
    nothing changed, when an active admin would stop being one (deactivated, or given another
    role) and it is the asker's own account, or no other active admin is left: the first locks
    the asker out in one request, the second leaves no user who can manage users.
    """
    # the user and every active admin, locked in id order (SELECT ... FOR UPDATE on PostgreSQL;
    # on SQLite each transaction holds the write lock): two admins demoting each other at once
    # cannot both count the other as the admin who remains
    rows = session.scalars(
        select(User)
        .where(or_(User.id == user_id, and_(User.role == Role.ADMIN, User.is_active.is_(True))))
        .order_by(User.id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    user = next((u for u in rows if u.id == user_id), None) or get_user(session, user_id)
    new_role = user.role if role is None else Role(role)
    new_active = user.is_active if is_active is None else is_active
    if user.is_active and user.role == Role.ADMIN and not (new_active and new_role == Role.ADMIN):
        verb = "demote" if new_active else "deactivate"
        if actor_id == user_id:
            raise AdminLockout(f"an admin cannot {verb} their own account (user {user_id}); another admin must",
                               user_id=user_id)
        if len(rows) == 1:  # the user is the only active admin
            raise AdminLockout(f"user {user_id} is the last active admin and cannot be {verb}d; "
                               "make another user admin first", user_id=user_id)
    user.role, user.is_active = new_role, new_active
    flush(session, f"user {user_id}")
    return user


def create_token(session: Session, user_id: int, *, token_hash: str, name: str = "") -> ApiToken:
    """Store a new token for a user by its SHA-256 hex digest (the plaintext is never stored)."""
    user = get_user(session, user_id)
    if not user.is_active:
        raise Conflict(f"user {user_id} is deactivated: no new tokens", user_id=user_id)
    if len(token_hash) != 64:
        raise InvalidInput("token_hash must be a SHA-256 hex digest", field="token_hash")
    token = ApiToken(user_id=user_id, name=name, token_hash=token_hash)
    session.add(token)
    flush(session, f"token for user {user_id}")
    return token


def find_active_token(session: Session, token_hash: str) -> ApiToken | None:
    """The unrevoked token of an active user with this hash, or None."""
    return session.scalar(
        select(ApiToken)
        .join(User, User.id == ApiToken.user_id)
        .where(ApiToken.token_hash == token_hash, ApiToken.revoked_at.is_(None), User.is_active.is_(True))
    )


def touch_token(session: Session, token: ApiToken, *, every: dt.timedelta = dt.timedelta(minutes=1)) -> None:
    """Record that a token was used, at most once per ``every`` so reads stay cheap."""
    now = utcnow()
    if token.last_used_at is None or now - token.last_used_at >= every:
        token.last_used_at = now
        session.flush()


def get_token(session: Session, token_id: int) -> ApiToken:
    """The token with this id, or NotFound."""
    token = session.get(ApiToken, token_id)
    if token is None:
        raise NotFound(f"token {token_id} does not exist", token_id=token_id)
    return token


def list_tokens(session: Session, user_id: int, *, offset: int = 0, limit: int = 50) -> Page[ApiToken]:
    """A user's tokens (revoked ones too) by id."""
    get_user(session, user_id)
    stmt = select(ApiToken).where(ApiToken.user_id == user_id).order_by(ApiToken.id)
    return paginate(session, stmt, offset=offset, limit=limit)


def revoke_token(session: Session, token_id: int) -> ApiToken:
    """Revoke a token. Conflict if it is already revoked."""
    token = get_token(session, token_id)
    if token.revoked_at is not None:
        raise Conflict(f"token {token_id} was already revoked", token_id=token_id)
    token.revoked_at = utcnow()
    flush(session, f"token {token_id}")
    return token
