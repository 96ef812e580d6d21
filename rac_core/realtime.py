"""Per-thread CPU priority (Linux: nice levels are per thread) for the control loop and its helpers.

The station's loop thread asks for a better nice level than the rest of the process
(``raise_thread_priority``). Threads inherit the level of the thread that starts them, so a thread
the loop starts for other work (the policy runner's inference thread after a hot swap) goes back
to the process's level first (``priority_as_process``).
"""

from __future__ import annotations

import logging
import os
import threading

log = logging.getLogger(__name__)


def _thread_id() -> int | None:
    get_native_id = getattr(threading, "get_native_id", None)
    if get_native_id is None or not hasattr(os, "setpriority"):
        return None
    return get_native_id()


def raise_thread_priority(nice: int) -> int | None:
    """Set the calling thread's nice level; returns the level it has after (None: no per-thread levels).

    A refused raise (no ``CAP_SYS_NICE``, or a ``RLIMIT_NICE`` that does not allow it) leaves the
    level as it was and is logged, never raised: the caller runs either way.
    """
    tid = _thread_id()
    if tid is None:
        return None
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
    except OSError as exc:  # PermissionError without CAP_SYS_NICE
        log.info("thread %d stays at nice %d (asked for %d: %s)", tid, os.getpriority(os.PRIO_PROCESS, tid), nice, exc)
    return os.getpriority(os.PRIO_PROCESS, tid)


def priority_as_process() -> None:
    """Put the calling thread back at the nice level of the process's main thread (always allowed
    when it lowers the priority; a thread already at or below that level is left alone)."""
    tid = _thread_id()
    if tid is None:
        return
    process = os.getpriority(os.PRIO_PROCESS, os.getpid())
    if os.getpriority(os.PRIO_PROCESS, tid) < process:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, process)
        except OSError:  # pragma: no cover - lowering one's own priority is always permitted
            log.warning("thread %d could not go back to nice %d", tid, process)
