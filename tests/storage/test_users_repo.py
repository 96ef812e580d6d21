"""storage.repositories.users.update_user: no change leaves an admin locked out, on either backend.

An admin may not deactivate or demote their own account, and nobody may deactivate or demote the
last active admin; the refusal is an AdminLockout (a Conflict, 409 in the API) and changes nothing.
"""

from __future__ import annotations

import threading

import pytest
from sqlalchemy import text

from rac_core.errors import AdminLockout, Conflict, NotFound
from rac_core.vocabulary import Role
from storage.db import Database
from storage.repositories import users
from tests.waiting import wait_until

# Lock waits of this test's own database. pg_locks is cluster-wide, and a row-lock wait is on a
# transaction id (no database column), so the waiter's session says which database it is in: a
# wait in another test's database (another pytest-xdist worker) must not count as bob's.
WAITING_HERE = ("SELECT count(*) FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid"
                " WHERE NOT l.granted AND a.datname = current_database()")


def _make(db: Database, name: str, role: Role) -> int:
    with db.session() as s:
        return users.create_user(s, name=name, role=role).id


def _state(db: Database, user_id: int) -> tuple[Role, bool]:
    with db.session() as s:
        user = users.get_user(s, user_id)
        return user.role, user.is_active


@pytest.mark.parametrize("change", [{"is_active": False}, {"role": Role.SUPERVISOR}, {"role": Role.OPERATOR},
                                    {"role": Role.OPERATOR, "is_active": False}])
def test_an_admin_cannot_lock_themselves_out_even_beside_other_admins(db, change):
    me, other = _make(db, "ada", Role.ADMIN), _make(db, "bob", Role.ADMIN)
    with pytest.raises(AdminLockout, match=f"cannot .* their own account \\(user {me}\\)") as refused:
        with db.session() as s:
            users.update_user(s, me, actor_id=me, **change)
    assert isinstance(refused.value, Conflict) and refused.value.context == {"user_id": me}
    assert _state(db, me) == (Role.ADMIN, True)
    with db.session() as s:  # another admin may
        assert users.update_user(s, me, actor_id=other, **change).id == me
    assert _state(db, me) == (change.get("role", Role.ADMIN), change.get("is_active", True))


def test_the_last_active_admin_cannot_be_deactivated_or_demoted_by_anyone(db):
    only = _make(db, "ada", Role.ADMIN)
    retired = _make(db, "old", Role.ADMIN)
    with db.session() as s:
        users.update_user(s, retired, is_active=False, actor_id=only)  # a deactivated admin is no admin left
    for change, verb in (({"is_active": False}, "deactivated"), ({"role": Role.SUPERVISOR}, "demoted")):
        with pytest.raises(AdminLockout, match=f"user {only} is the last active admin and cannot be {verb}"):
            with db.session() as s:
                users.update_user(s, only, actor_id=None, **change)  # the bootstrap admin token
    assert _state(db, only) == (Role.ADMIN, True)


def test_changes_that_leave_an_active_admin_are_taken(db):
    me = _make(db, "ada", Role.ADMIN)
    op = _make(db, "olga", Role.OPERATOR)
    retired = _make(db, "old", Role.ADMIN)
    with db.session() as s:
        assert users.update_user(s, me, role=Role.ADMIN, is_active=True, actor_id=me).role == Role.ADMIN
        users.update_user(s, retired, is_active=False, actor_id=me)
        users.update_user(s, retired, role=Role.OPERATOR, actor_id=me)  # an inactive admin is no admin
        users.update_user(s, op, role=Role.SUPERVISOR, actor_id=me)
    assert _state(db, retired) == (Role.OPERATOR, False) and _state(db, op) == (Role.SUPERVISOR, True)
    with db.session() as s:
        assert users.update_user(s, op, role=Role.ADMIN, actor_id=me).role == Role.ADMIN
        users.update_user(s, me, role=Role.OPERATOR, actor_id=op)  # olga is an active admin now
    assert _state(db, me) == (Role.OPERATOR, True)


def test_two_admins_demoting_each_other_at_once_leave_one_admin(db):
    ada, bob = _make(db, "ada", Role.ADMIN), _make(db, "bob", Role.ADMIN)
    second: list[BaseException | None] = []

    def bob_demotes_ada() -> None:
        try:
            with db.session() as s:
                users.update_user(s, ada, role=Role.OPERATOR, actor_id=bob)
            second.append(None)
        except BaseException as exc:  # noqa: BLE001 - asserted below
            second.append(exc)

    thread = threading.Thread(target=bob_demotes_ada)
    with db.session() as s:
        users.update_user(s, bob, role=Role.OPERATOR, actor_id=ada)  # not committed yet
        thread.start()
        if not db.is_sqlite:  # there each transaction takes the database's write lock: bob's waits in BEGIN
            with db.engine.connect() as watcher:
                wait_until(lambda: second or watcher.execute(text(WAITING_HERE)).scalar(), 20,
                           "bob's update waiting on the admins' row locks")
    thread.join(30)
    assert not thread.is_alive()
    assert isinstance(second[0], AdminLockout) and "last active admin" in second[0].message, second
    assert _state(db, ada) == (Role.ADMIN, True) and _state(db, bob) == (Role.OPERATOR, True)


def test_an_unknown_user_is_not_found(db):
    with pytest.raises(NotFound, match="user 999 does not exist"), db.session() as s:
        users.update_user(s, 999, is_active=False, actor_id=None)
