"""A simulation study (``rac study run``): protocols side by side at equal human effort.

A study is a named set of arms, each a protocol of collection after one shared round 0:

- ``batched``: full scripted demonstrations (``batched_demos``: its one round 1 spends K*B frames);
- ``hg_dagger``: corrections from the current state, the policy resumes after hand-back;
- ``rac_rule2_only``: RaC without rule 1: correct from the current state, the episode ends;
- ``rac``: recover, then correct, the episode ends.

One concept per module: ``config`` (what a study runs, the profiles), ``runner`` (its steps in
processes, resumable), ``report`` (the rows from the DB, the findings, ``report.md``),
``figures`` (the PNGs), ``publish`` (report.json, report.md, the figures and the DB's copy).
``run_study`` runs what is left and writes ``DIR/report.md``,
``DIR/report.json`` (every number of the table, the findings and the data of every figure) and
the figures, and keeps the same report in the DB (``storage.repositories.studies``), written
again after every finished step, where the supervisor page (``/supervisor``, Studies) draws it.
"""

from __future__ import annotations

import importlib
from typing import Any

from server.study.config import ARMS, PROFILES, StudyConfig

__all__ = ["ARMS", "PROFILES", "REPORT_JSON", "REPORT_MD", "Event", "Study", "StudyConfig", "StudyPaths",
           "available_cores", "run_study", "write_progress", "write_report"]

# The runner and the report import storage and the simulator (the steps' processes torch, the
# figures matplotlib); the config does not. They load on first use, so the API (whose study routes
# read configs) starts without them.
_LAZY = {"Event": "runner", "Study": "runner", "StudyPaths": "runner", "available_cores": "runner",
         "REPORT_JSON": "publish", "REPORT_MD": "publish", "run_study": "publish", "write_progress": "publish",
         "write_report": "publish"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"server.study.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'server.study' has no attribute {name!r}")
