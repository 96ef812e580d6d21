"""README is the manual: it opens with the two commands, lists every command and setting, and its
collection round runs as written against a live ``rac serve``: the worker trains pi_0 with the
recipe the README states, and ana, the operator it creates and assigns, drives sim-1 in the
console (Chromium)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer.main

from rac_app.cli import app
from server.settings import Settings
from tests.webui.conftest import artifacts, browser, gui_input, press, sign_in  # noqa: F401 (fixtures)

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


# The README's training throughput: where it comes from, and the bench prints that quantity by name.
README_THROUGHPUT = re.compile(
    r"The worker reports training throughput as `samples_per_s` \(`TrainProgress\.samples_per_s`.*?"
    r"The figure quoted here comes from `python (bench/bench_training\.py)`.*?the same quantity under the same"
    r"\s+name \(its\s+last\s+line, `samples_per_s N`\):\s+([\d,]+) on one idle core in float32.*?"
    r"measured\s+at\s+commit\s+([0-9a-f]{7,40})", re.S)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_readme_throughput_is_the_figure_bench_training_prints_by_that_name():
    """A timing cannot be checked in a test: what is checked is that the README's figure says which
    bench printed it and at which commit, and that the bench (run here at a few steps) prints the
    worker's ``samples_per_s`` under that name on its last line, as the README says it does."""
    import os
    import subprocess
    import sys

    stated = README_THROUGHPUT.search(README)
    assert stated, "the README no longer says where its samples/s figure comes from, as this test reads it"
    bench, figure, _ = stated.groups()
    assert int(figure.replace(",", "")) > 0
    root = Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, bench, "--steps", "4", "--samples", "512"], cwd=root, text=True,
                         capture_output=True, timeout=540, env={**os.environ, "COLUMNS": "100"})
    assert run.returncode == 0, run.stderr[-3000:]
    lines = [line for line in run.stdout.splitlines() if line.strip()]
    # the recipe trains in float32, as the README's figure is
    assert re.fullmatch(r"samples_per_s [\d,]+ \(float32, the recipe's precision; .*\)", lines[-1]), lines[-1]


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
    try:
        while True:
            assert proc.poll() is None, f"rac serve exited:\n{(cwd / 'serve.log').read_text()}"
            try:
                if httpx.get(f"http://127.0.0.1:{env['RAC_PORT']}/api/v1/health", timeout=2).status_code == 200:
                    return proc
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"rac serve did not answer in {SERVER_START_S:.0f} s"
            time.sleep(0.3)
    except BaseException:
        proc.kill()  # a server that never answered is not left running
        proc.wait()
        raise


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


class ReadmeRound:
    """The README's collection round, run once against a live ``rac serve`` for this module's tests."""

    def __init__(self, tmp_path: Path) -> None:
        import os
        import sys

        self.port, self.viser_port, bin_dir = _free_port(), _free_port(), Path(sys.executable).parent
        activate = bin_dir / "activate"
        env = {k: v for k, v in os.environ.items() if k not in ("RAC_DATABASE_URL", "RAC_ADMIN_TOKEN")}
        self.data_dir = tmp_path / "rac-data"
        env.update(RAC_DATA_DIR=str(self.data_dir), RAC_PORT=str(self.port), RAC_VISER_PORT=str(self.viser_port),
                   RAC_CAMERA_WIDTH="64", RAC_CAMERA_HEIGHT="64", MUJOCO_GL=env.get("MUJOCO_GL", "egl"))
        self.substitutions = {text: r.format(activate=f". {activate}" if activate.exists()
                                             else f'export PATH="{bin_dir}:$PATH"') for text, r in FAST.items()}
        self.commands = collection_round_commands()
        self.results: list[tuple[str, int, str]] = []  # (README command, exit status, output), in order
        self.server = _start_server(env, tmp_path)
        try:
            self.shell = Shell(env, tmp_path)
        except BaseException:
            _stop_server(self.server)
            raise

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.port}/api/v1"

    @property
    def console_url(self) -> str:
        return f"http://127.0.0.1:{self.viser_port}"

    def run(self) -> None:
        """Run the block's commands in order, up to the first that fails."""
        for command in self.commands:
            rc, output = self.shell.run(_fast(command, self.substitutions), STEP_TIMEOUT_S)
            self.results.append((command, rc, output))
            if rc != 0:
                return

    def ran_through(self) -> None:
        """Fail, naming the command, unless every command of the block exited 0."""
        for command, rc, output in self.results:
            assert rc == 0, f"`{command}` exited {rc}:\n{output}"
        assert len(self.results) == len(self.commands)

    def output_of(self, start: str) -> str:
        """The output of the first command of the block that starts with ``start``."""
        return next(output for command, _, output in self.results if command.startswith(start))

    def close(self) -> None:
        self.shell.close()
        _stop_server(self.server)


@pytest.fixture(scope="module")
def readme_round(tmp_path_factory):
    """The README's collection round, run as written (at test sizes) against a live ``rac serve``."""
    commands = collection_round_commands()
    assert len(commands) == len(CHECKS), "see test_the_collection_round_block_has_a_check_for_each_command"
    done = ReadmeRound(tmp_path_factory.mktemp("readme"))
    try:
        done.run()
        yield done
    finally:
        done.close()


ADMIN = {"Authorization": "Bearer rac-dev-admin-token"}  # the bootstrap admin token the README signs in with


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_readme_collection_round_runs_against_a_live_server(readme_round):
    import httpx

    readme_round.ran_through()
    for (command, _, output), (_, expected) in zip(readme_round.results, CHECKS, strict=True):
        for pattern in expected:
            assert re.search(pattern, output), f"`{command}` did not print /{pattern}/:\n{output}"
    # the live server sees what the commands did
    api = readme_round.api
    rounds = httpx.get(f"{api}/experiments/1/rounds", headers=ADMIN, timeout=10).json()["items"]
    assert [(r["index"], r["status"]) for r in rounds] == [(0, "trained"), (1, "collecting")]
    assert httpx.get(f"{api}/checkpoints", headers=ADMIN, timeout=10).json()["total"] == 1


README_RECIPE = re.compile(r"`sim-cpu`\s+trains\s+with\s+its\s+recipe\s+\(`rac_core\.policy\.recipes`:\s+batch\s+(\d+),"
                           r"\s+lr\s+([\d.e-]+)\s+with\s+a\s+(\w+)\s+decay,\s+(\d+)\s+epochs")


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_the_readme_recipe_is_what_the_worker_trained_pi_0_with(readme_round):
    """``--policy sim-cpu`` trains with the recipe the README states: batch, lr, its schedule and
    warm-up, read from the checkpoint the README's `rac worker --once` wrote (its optimiser
    included); ``--steps`` sets the length instead of the recipe's epochs."""
    import httpx

    from rac_core.policy.checkpoint import load_checkpoint
    from rac_core.policy.recipes import training_recipe
    from rac_core.policy.train_config import TrainConfig

    readme_round.ran_through()
    stated = README_RECIPE.search(README)
    assert stated, "the README no longer states sim-cpu's recipe as this test reads it"
    recipe = training_recipe("sim-cpu")
    batch, lr, schedule, epochs = stated.groups()
    assert (int(batch), float(lr), schedule, float(epochs)) == (
        recipe["batch_size"], recipe["lr"], recipe["lr_schedule"], recipe["epochs"]), "README and recipe disagree"

    steps = int(re.search(r"--steps (\d+)", FAST["--steps 2000"]).group(1))  # what the test ran for 2000
    ckpt = httpx.get(f"{readme_round.api}/checkpoints/1", headers=ADMIN, timeout=10).json()
    assert ckpt["config"]["policy"]["name"] == "sim-cpu"
    train = ckpt["config"]["train"]
    assert {k: train[k] for k in recipe} == {**recipe, "epochs": 0.0}, "the worker did not train with the recipe"
    assert train["steps"] == ckpt["metrics"]["steps"] == steps

    state = load_checkpoint(readme_round.data_dir / "artifacts" / ckpt["path"])
    assert TrainConfig.from_dict(state["train_config"]) == TrainConfig.from_dict(train)
    assert state["step"] == steps
    # the optimiser's learning rate at the last step: the recipe's warm-up (the whole of 20 steps)
    used = [group["lr"] for group in state["optimizer"]["param_groups"]]
    assert used and used == pytest.approx([recipe["lr"] * steps / recipe["warmup_steps"]] * len(used))
    assert used == pytest.approx([TrainConfig.from_dict(train).lr_at(steps - 1)] * len(used))


def _phase(readme_round: ReadmeRound, token: str, phase: str, timeout: float = 30.0) -> dict:
    """The station's state (``GET /stations/1/state``, as ``token``) once its phase is ``phase``."""
    import httpx

    from tests.waiting import wait_for

    def state() -> dict:
        response = httpx.get(f"{readme_round.api}/stations/1/state", headers={"Authorization": f"Bearer {token}"},
                             timeout=30)
        assert response.status_code == 200, response.text
        return response.json()

    return wait_for(state, lambda s: s["snapshot"]["phase"] == phase, timeout, f"phase {phase!r}", 0.2)


@pytest.mark.slow
@pytest.mark.browser
@pytest.mark.timeout(1800)
def test_after_the_readme_round_ana_drives_sim_1_in_the_console(readme_round, browser, artifacts):
    """The README's operator, with the token `rac token create ana` printed and the station `rac
    station assign` gave her, signs in to the console, runs pi_0 on sim-1, takes over with the
    gizmo clutch, recovers, corrects and hands back: her episode is recorded in round 1 as hers,
    on checkpoint 1."""
    import httpx

    readme_round.ran_through()
    token = re.search(r"(?m)^(rac_[\w-]{20,})$", readme_round.output_of("rac user create ana")).group(1)
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        sign_in(page, readme_round.console_url, token)
        page.get_by_text("Signed in as ana (operator)").wait_for(timeout=30_000)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)  # sim-1 is hers to drive
        assert gui_input(page, "Round").input_value() == "first · round 1 · intervention"

        press(page, "Start episode")
        state = _phase(readme_round, token, "policy")
        assert state["snapshot"]["running"] and state["snapshot"]["mode"] == "rac"
        press(page, "Engage gizmo clutch")
        state = _phase(readme_round, token, "recovery")
        assert state["snapshot"]["clutch"] is True
        page.get_by_text("CLUTCH ENGAGED: HUMAN DRIVES").wait_for(timeout=10_000)
        page.screenshot(path=str(artifacts / "readme_ana_recovery.png"))
        press(page, "Recovered, now correcting")
        _phase(readme_round, token, "correction")
        press(page, "End intervention")
        _phase(readme_round, token, "ended")
        page.get_by_text("PHASE: ENDED").first.wait_for(timeout=10_000)
        assert errors == []
    finally:
        page.close()

    from tests.waiting import wait_for

    def hers() -> list[dict]:
        listed = httpx.get(f"{readme_round.api}/episodes", params={"round_id": 2, "station_id": 1}, headers=ADMIN,
                           timeout=10).json()["items"]
        return [e for e in listed if e["status"] == "complete"]

    (episode,) = wait_for(hers, lambda items: len(items) == 1, 30, "ana's episode was not committed", 0.3)
    ana = httpx.get(f"{readme_round.api}/users/me", headers={"Authorization": f"Bearer {token}"}, timeout=10).json()
    assert (episode["operator_id"], ana["name"]) == (ana["user_id"], "ana")
    assert episode["intervened"] and episode["human_frames"] > 0
    assert episode["policy_checkpoint_id"] == 1  # pi_0, which `rac worker --once` registered
