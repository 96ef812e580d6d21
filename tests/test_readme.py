"""README is the manual: it opens with the two commands, lists every command and setting, and its
collection round runs as written against a live ``rac serve``."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer.main

from rac_app.cli import app
from server.settings import Settings

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _command_paths(command, prefix=()):
    subcommands = getattr(command, "commands", None)
    if subcommands:
        for name, sub in subcommands.items():
            yield from _command_paths(sub, (*prefix, name))
    else:
        yield " ".join(prefix)


def test_readme_opens_with_make_run_and_make_test():
    head = README[:400]
    assert "make run" in head and "make test" in head


def test_readme_lists_every_cli_command():
    paths = list(_command_paths(typer.main.get_command(app)))
    assert len(paths) >= 14
    missing = [p for p in paths if f"`rac {p}" not in README]
    assert not missing, f"README does not document: {missing}"


def test_readme_lists_every_setting():
    missing = [name for name in Settings.model_fields if f"RAC_{name.upper()}" not in README]
    assert not missing, f"README does not document: {missing}"


# -- the collection round, run as written against a live `rac serve` ------------------------------

ROUND_HEADING = "## A collection round, command by command"
SERVER_START_S = 120.0  # a busy CI machine may take this long to migrate and start the sim station
STEP_TIMEOUT_S = 600.0  # the longest one README command may take at the test's sizes on a loaded machine

# README text -> what the test runs in its place: the same commands at test sizes and on free ports.
# Every key must be in the block, so a README edit that drops one fails here and names it.
FAST = {
    ". .venv/bin/activate": "{activate}",
    "--steps 2000": "--steps 20",
    "--round 0 --episodes 20": "--round 0 --episodes 2 --max-seconds 4",
    "--episodes 10": "--episodes 1 --max-seconds 4",
    "--trials 10 --max-seconds 30": "--trials 2 --max-seconds 3 --workers 1",
}

# In order: the start of each command of the block, and what its output must show.
CHECKS = [
    (". .venv/bin/activate", []),
    ("rac user create ana", [r"created user 'ana' \(id 1, role operator\)", r"(?m)^rac_[\w-]{20,}$"]),
    ("rac station assign sim-1", [r"station 'sim-1' \(id 1\) now has operator 'ana' \(operator\)"]),
    ("rac task create", [r"created task 'bimanual-assembly' \(id 1\): insert_block -> seat_cap -> place_on_platform"]),
    ("rac experiment create first", [r"created experiment 'first' \(id 1\) on task 1: rac", r"training sim-cpu, 20 steps"]),
    ("rac round open", [r"opened round 0 \(id 1\) of experiment 1: collecting, budget 40000 frames"]),
    ("rac collect --experiment 1 --round 0", [r"demo\[0-\d+\]", r"ran 2 episodes",
                                              r"cameras: recorded overhead [1-9]\d*, left_wrist [1-9]"]),
    ("rac round close", [r"closed round 0 \(id 1\) of experiment 1: charged \d+ of 40000 frames; training job 1 queued"]),
    ("rac worker --once", [r"job 1: succeeded, 20 steps, loss [\d.]+, checkpoint 1"]),
    ("rac round open", [r"opened round 1 \(id 2\) of experiment 1: collecting"]),
    ("rac collect --experiment 1 --round 1", [r"ran 1 episode", r"round collecting"]),
    ("rac eval --checkpoint 1", [r"evaluation 1 of checkpoint 1: 2 trials", r"success rate +[\d.]+ +\(95% Wilson"]),
]


def collection_round_commands() -> list[str]:
    """The shell commands of the README's collection round, continuation lines joined."""
    after = README.split(ROUND_HEADING, 1)[1]
    block = after.split("```sh\n", 1)[1].split("\n```", 1)[0]
    commands, current = [], ""
    for line in block.splitlines():
        current += line
        if current.endswith("\\"):
            current = current[:-1]
            continue
        if current.strip():
            commands.append(current.strip())
        current = ""
    return commands


class Shell:
    """One bash process the commands run in one after another (variables and ``export`` carry over)."""

    def __init__(self, env: dict[str, str], cwd: Path) -> None:
        import queue
        import subprocess
        import threading

        self.proc = subprocess.Popen(["bash", "--noprofile", "--norc"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=cwd)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(line) for line in self.proc.stdout], daemon=True).start()

    def run(self, command: str, timeout: float) -> tuple[int, str]:
        """Run ``command`` (stdin from /dev/null); its exit status and output (stdout and stderr)."""
        import queue
        import time
        import uuid

        marker = f"__readme_step_{uuid.uuid4().hex}__"
        self.proc.stdin.write(f"{{ {command}\n}} < /dev/null\n__rc=$?; echo; echo {marker} $__rc\n")
        self.proc.stdin.flush()
        deadline, out = time.monotonic() + timeout, []
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"`{command}` still running after {timeout:.0f} s; output so far:\n"
                                     + "".join(out)) from None
            if line.startswith(marker):
                return int(line.split()[1]), "".join(out)
            out.append(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=10)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(env: dict[str, str], cwd: Path):  # type: ignore[no-untyped-def]
    """`rac serve` as a process, once /api/v1/health answers (a deadline, the log if it exits)."""
    import subprocess
    import sys
    import time

    import httpx

    log = (cwd / "serve.log").open("w")
    proc = subprocess.Popen([sys.executable, "-c", "from rac_app.cli import app; app()", "serve"],
                            env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + SERVER_START_S
    while True:
        assert proc.poll() is None, f"rac serve exited:\n{(cwd / 'serve.log').read_text()}"
        try:
            if httpx.get(f"http://127.0.0.1:{env['RAC_PORT']}/api/v1/health", timeout=2).status_code == 200:
                return proc
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"rac serve did not answer in {SERVER_START_S:.0f} s"
        time.sleep(0.3)


def _stop_server(proc) -> None:  # type: ignore[no-untyped-def]
    import signal
    import subprocess

    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _fast(command: str, substitutions: dict[str, str]) -> str:
    for text, replacement in substitutions.items():
        command = command.replace(text, replacement)
    return command


def test_the_collection_round_block_has_a_check_for_each_command():
    commands = collection_round_commands()
    block = "\n".join(commands)
    missing = [text for text in FAST if text not in block]
    assert not missing, f"the README's collection round lost {missing}: update FAST in this test"
    starts = [prefix for prefix, _ in CHECKS]
    assert len(commands) == len(CHECKS) and all(c.startswith(p) for c, p in zip(commands, starts, strict=True)), (
        "the README's collection round changed: update CHECKS in this test\n" + "\n".join(commands))


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_readme_collection_round_runs_against_a_live_server(tmp_path):
    import os
    import sys

    import httpx

    commands = collection_round_commands()
    assert len(commands) == len(CHECKS), "see test_the_collection_round_block_has_a_check_for_each_command"
    port, bin_dir = _free_port(), Path(sys.executable).parent
    activate = bin_dir / "activate"
    env = {k: v for k, v in os.environ.items() if k not in ("RAC_DATABASE_URL", "RAC_ADMIN_TOKEN")}
    env.update(RAC_DATA_DIR=str(tmp_path / "rac-data"), RAC_PORT=str(port), RAC_VISER_PORT=str(_free_port()),
               RAC_CAMERA_WIDTH="64", RAC_CAMERA_HEIGHT="64", MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
    substitutions = {text: r.format(port=port, activate=f". {activate}" if activate.exists()
                                    else f'export PATH="{bin_dir}:$PATH"') for text, r in FAST.items()}
    server = _start_server(env, tmp_path)
    shell = Shell(env, tmp_path)
    try:
        for command, (_, expected) in zip(commands, CHECKS, strict=True):
            rc, output = shell.run(_fast(command, substitutions), STEP_TIMEOUT_S)
            assert rc == 0, f"`{command}` exited {rc}:\n{output}"
            for pattern in expected:
                assert re.search(pattern, output), f"`{command}` did not print /{pattern}/:\n{output}"
        # the live server sees what the commands did
        headers = {"Authorization": "Bearer rac-dev-admin-token"}
        api = f"http://127.0.0.1:{port}/api/v1"
        rounds = httpx.get(f"{api}/experiments/1/rounds", headers=headers, timeout=10).json()["items"]
        assert [(r["index"], r["status"]) for r in rounds] == [(0, "trained"), (1, "collecting")]
        assert httpx.get(f"{api}/checkpoints", headers=headers, timeout=10).json()["total"] == 1
    finally:
        shell.close()
        _stop_server(server)
