"""`make run` on a fresh clone: pip installs without its build chatter (a fresh install once printed
about 190 lines of warnings), and the last command is `rac serve`, whose start-up ends by saying
where the console, /supervisor and /vr are and which token signs in (tests/rac_app/test_serve.py)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_make_run_installs_quietly_and_ends_with_rac_serve():
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    # -n: print the commands a fresh clone runs (-B: as if nothing were built yet), run none of them;
    # as a user's shell would run it: under `make test` the inherited MAKELEVEL/MAKEFLAGS make it a
    # sub-make, which adds "make[1]: Entering directory" lines around the commands
    env = {k: v for k, v in os.environ.items() if k not in ("MAKELEVEL", "MAKEFLAGS", "MFLAGS")}
    shown = subprocess.run(["make", "--no-print-directory", "-n", "-B", "run"], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    commands = [line.strip() for line in shown.stdout.splitlines() if line.strip()]
    installs = [c for c in commands if " install " in f" {c} " and "pip" in c]
    assert len(installs) >= 2, commands  # pip itself, then the project
    assert all("-qq" in c.split() for c in installs), installs
    printed = [c for c in commands if c.startswith("echo ")]
    assert len(printed) <= 1, printed  # one line saying what the wait is for
    assert commands[-1] == ".venv/bin/rac serve", commands


def _make_test_command(*overrides: str) -> str:
    """The last command `make test` would run (as a user's shell runs make), with ``overrides``."""
    inherited = ("MAKELEVEL", "MAKEFLAGS", "MFLAGS", "JOBS", "PYTEST_ARGS")  # a sub-make's, or a caller's
    env = {k: v for k, v in os.environ.items() if k not in inherited}
    shown = subprocess.run(["make", "--no-print-directory", "-n", "-B", "test", *overrides], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=60)
    assert shown.returncode == 0, shown.stderr
    return [line.strip() for line in shown.stdout.splitlines() if line.strip()][-1]


def test_make_test_runs_pytest_on_one_xdist_worker_per_core_and_takes_jobs_and_pytest_args():
    if shutil.which("make") is None:
        pytest.skip("make is not installed")
    cores = len(os.sched_getaffinity(0))  # what nproc counts
    default = _make_test_command()
    workers = int(default.split(" -n ", 1)[1].split()[0])
    assert default == f".venv/bin/python -m pytest -n {workers}"
    cap = re.search(r"(?m)^MAX_JOBS := (\d+)$", (ROOT / "Makefile").read_text())
    assert cap and workers == min(cores, int(cap.group(1)))
    assert _make_test_command("JOBS=1", "PYTEST_ARGS=-m 'not slow' -x") == \
        ".venv/bin/python -m pytest -n 1 -m 'not slow' -x"


def test_the_suite_is_distributed_by_file():
    """Module-scoped fixtures (the live stack, the README's collection round) are built once per
    file: under -n, pyproject's addopts send each test file whole to one worker."""
    import tomllib

    addopts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["addopts"]
    assert "--dist loadfile" in addopts
