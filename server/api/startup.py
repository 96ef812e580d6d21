"""What an app's start-up is busy with, for whoever tells a person how start-up goes.

Uvicorn serves nothing until the app's lifespan has started the stations and the app's services,
which on a loaded machine takes minutes (a render process's GL context, the viser console). The
lifespan and the services name each such step in ``app.state.startup``; ``rac serve`` reads it to
say what it is still starting instead of staying silent (``rac_app.cli.announce_when_serving``).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager


class StartupProgress:
    """The named start-up steps of one app: which is running now, and which one failed.

    Written by the thread that runs the lifespan, read from any thread.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._running: list[str] = []  # the steps entered and not left, outermost first
        self._failed: str | None = None

    @contextmanager
    def step(self, what: str) -> Iterator[None]:
        """Mark ``what`` (a noun phrase a person reads: "the operator console") as starting while
        the block runs; a block that raises marks it as the step that failed."""
        with self._lock:
            self._running.append(what)
        try:
            yield
        except BaseException:
            with self._lock:
                self._failed = what
            raise
        finally:
            with self._lock:
                self._running.remove(what)

    def running(self) -> str | None:
        """The innermost step starting now; None between steps and once start-up is over."""
        with self._lock:
            return self._running[-1] if self._running else None

    def failed(self) -> str | None:
        """The step whose start raised (start-up then fails); None while none has."""
        with self._lock:
            return self._failed
