"""Typed errors of the domain. Each says what was expected; the API maps them to HTTP codes in one place."""

from __future__ import annotations


class RacError(Exception):
    """Base of every error the project raises on purpose."""

    def __init__(self, message: str, **context: object) -> None:
        super().__init__(message)
        self.message = message
        self.context = context

    def __str__(self) -> str:  # pragma: no cover - trivial
        return self.message


class NotFound(RacError):
    """A referenced object does not exist (HTTP 404)."""


class Conflict(RacError):
    """The request conflicts with the current state, e.g. closing a closed round (HTTP 409)."""


class AdminLockout(Conflict):
    """A change would leave an admin locked out: an admin deactivating or demoting their own
    account, or the last active admin deactivated or demoted, which leaves no user who can
    manage users (HTTP 409)."""


class InvalidInput(RacError):
    """The input is well-formed but not acceptable (HTTP 422)."""


class PermissionDenied(RacError):
    """The caller's role does not allow this (HTTP 403)."""
