"""The one rule for configs read from files, jobs and checkpoints: a key that is not a field is refused.

A misspelt setting (``lr_shedule``) silently falling back to its default is the worst outcome for
an experimenter, so every config dataclass built from a mapping asks :func:`refuse_unknown_keys`
first.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from rac_core.errors import InvalidInput


def refuse_unknown_keys(cls: type, data: Mapping[str, Any], what: str) -> None:
    """Raise :class:`InvalidInput` naming every key of ``data`` that is not a field of dataclass ``cls``.

    ``what`` names the config in the message, e.g. ``"training config"``; the error's context
    holds ``keys`` (all unknown keys, sorted) and ``field`` (the first), for the API's 422.
    """
    known = sorted(f.name for f in dataclasses.fields(cls))
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise InvalidInput(f"unknown {what} keys: {unknown}; known: {known}", keys=unknown, field=unknown[0])
