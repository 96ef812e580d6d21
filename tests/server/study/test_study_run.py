"""``rac study run --profile quick`` end to end, as subprocesses on their own SQLite databases.

One uninterrupted run with two arms at a time (``--jobs 2``) gives the reference report; its
report.md, report.json and figures are checked against the DB. A second run of the same config,
serial (``--jobs 1``), is held at the start of the second episode of a round after round 0
(``HOLD_FILE_ENV``, so the kill point is certain) and killed there with SIGKILL, then resumed: its
report must equal the reference number for number (so resuming loses nothing and parallel arms
compute what serial ones do), and every round's ledger must equal the sum of what its episodes
were charged.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import func, select

from rac_core.budget import episode_accounting
from rac_core.evaluation import wilson_interval
from rac_core.vocabulary import EpisodeStatus, Outcome
from server.study import REPORT_JSON, REPORT_MD, StudyConfig
from server.study.runner import HOLD_FILE_ENV
from server.study.figures import NAMES, SIZE_PX
from server.study.report import table_line
from storage.db import Database
from storage.models import BudgetEntry, Episode, Experiment, Round
from storage.repositories import budget, evaluations, segments, studies
from tests.waiting import wait_until

RUN_TIMEOUT_S = 900  # one quick study: about 2 minutes on an idle 2-core machine, 5 to 10 on a loaded one
pytestmark = [pytest.mark.slow, pytest.mark.timeout(3 * RUN_TIMEOUT_S)]  # a test's runs and the reference's
QUICK = StudyConfig.profile("quick")
IDS = {"checkpoint_id", "evaluation_id"}  # differ between databases; everything else must not


class Run:
    """One study's database, data folder and output folder, and the ``rac`` command on them."""

    def __init__(self, root: Path) -> None:
        root.mkdir(parents=True)
        self.root, self.out = root, root / "out"
        self.url = f"sqlite:///{root / 'rac.db'}"  # not created: `rac study run` migrates a fresh database itself
        self.env = {**os.environ, "RAC_DATA_DIR": str(root / "data"), "RAC_DATABASE_URL": self.url}

    def command(self, *args: str) -> list[str]:
        return [sys.executable, "-c", "from rac_app.cli import app; app()", "study", "run", "--profile", "quick",
                "--out", str(self.out), *args]

    def run(self, *args: str) -> subprocess.CompletedProcess:
        """Run ``rac study run`` to its end; on a timeout or an error here its processes are killed."""
        study = subprocess.Popen(self.command(*args), env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, start_new_session=True)
        try:
            out, err = study.communicate(timeout=RUN_TIMEOUT_S)
        finally:
            _kill_group(study.pid)
        return subprocess.CompletedProcess(study.args, study.returncode, out, err)

    def start(self, *args: str, hold: Path) -> subprocess.Popen:
        """Start the study; it stops for good at the hold point (``HOLD_FILE_ENV``) and writes ``hold``."""
        return subprocess.Popen(self.command(*args), env={**self.env, HOLD_FILE_ENV: str(hold)},
                                stdout=subprocess.DEVNULL, stderr=open(self.root / "killed.log", "w"),
                                start_new_session=True)

    def report(self) -> dict:
        return json.loads((self.out / REPORT_JSON).read_text())


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Run:
    """An uninterrupted quick study, two arms at a time."""
    ref = Run(tmp_path_factory.mktemp("study") / "reference")
    done = ref.run("--jobs", "2", "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    assert json.loads(done.stdout.strip().splitlines()[-1]) == ref.report()  # --json: report.json, alone on stdout
    return ref


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path.name} is not a PNG"
    return struct.unpack(">II", head[16:24])


def _without_ids(value):
    if isinstance(value, dict):
        return {k: _without_ids(v) for k, v in value.items() if k not in IDS and k != "experiments"}
    if isinstance(value, list):
        return [_without_ids(v) for v in value]
    return value


def test_the_report_table_json_and_figures_show_what_the_db_holds(reference):
    report = reference.report()
    rows = report["rows"]
    expected = [(arm, k) for arm in QUICK.arms for k in range(QUICK.last_round(arm) + 1)]
    assert [(r["arm"], r["round"]) for r in rows] == expected  # every arm shown, the losers too
    table = (reference.out / REPORT_MD).read_text()
    db = Database(reference.url)
    try:
        with db.session() as s:
            stored = studies.get_report(s, QUICK.name)  # the supervisor page's copy: report.json, complete
            assert stored.complete and stored.report == report
            d0 = s.scalar(select(func.sum(Episode.human_frames)).join(Round).where(
                Round.experiment_id == report["experiments"]["round-0"], Round.index == 0))
            for row in rows:
                assert table_line(row) in table  # every number of the table comes from report.json
                trials = evaluations.get_evaluation(s, row["evaluation_id"]).trials
                wins = sum(t.success for t in trials)
                interval = wilson_interval(wins, len(trials))
                assert len(trials) == QUICK.trials and row["successes"] == wins
                assert (row["success"], row["success_low"], row["success_high"]) == (
                    interval.estimate, interval.low, interval.high)
                assert row["self_recoveries_per_rollout"] == sum(t.recoveries for t in trials) / len(trials)
                summary = evaluations.get_evaluation(s, row["evaluation_id"]).summary
                assert row["milestones"] == {k: m["rate"] for k, m in summary["milestones"].items()}
                won = [t.length for t in trials if t.success]
                assert row["successful_length_mean"] == (sum(won) / len(won) if won else None)
                exp = report["experiments"][row["arm"]]
                arm_frames = s.scalar(select(func.coalesce(func.sum(Episode.human_frames), 0)).join(Round).where(
                    Round.experiment_id == exp, Round.index >= 1, Round.index <= row["round"]))
                assert row["human_frames"] == d0 + arm_frames  # cumulative, D_0 counted once
                if row["round"] >= 1:
                    split = segments.human_frames_by_kind(s, budget.round_by_index(s, exp, row["round"]).id)
                    assert (row["recovery_frames"], row["correction_frames"], row["interventions"]) == (
                        split["recovery"], split["correction"], split["interventions"])
    finally:
        db.dispose()
    by = {(r["arm"], r["round"]): r for r in rows}
    assert len({by[arm, 0]["evaluation_id"] for arm in QUICK.arms}) == 1  # one pi_0, evaluated once
    assert by["batched", 1]["interventions"] == 0 and by["rac", 1]["recovery_frames"] > 0
    assert by["hg_dagger", 1]["recovery_frames"] == by["rac_rule2_only", 1]["recovery_frames"] == 0

    figures = report["figures"]
    assert set(figures) == set(NAMES)
    pngs = {name: reference.out / figures[name]["file"] for name in NAMES}
    assert {name: _png_size(p) for name, p in pngs.items()} == {name: SIZE_PX for name in NAMES}
    assert len({p.read_bytes() for p in pngs.values()}) == len(NAMES)  # six different pictures
    assert all(f"]({figures[name]['file']})" in table for name in NAMES)
    scaling = figures["scaling"]["data"]
    for arm in QUICK.arms:
        mine = [r for r in rows if r["arm"] == arm]
        assert scaling[arm]["human_frames"] == [r["human_frames"] for r in mine]
        assert scaling[arm]["success_low"] == [r["success_low"] for r in mine]
        histogram = figures["lengths"]["data"]["arms"][arm]
        assert sum(histogram["all"]) == QUICK.trials and sum(histogram["successful"]) == mine[-1]["successes"]
        composition = figures["composition"]["data"][arm]
        assert composition["correction_frames"] == [r["correction_frames"] for r in mine[1:]]
    fit = figures["recoveries_vs_success"]["data"]
    assert len(fit["points"]) == len(rows) - len(QUICK.arms) + 1  # pi_0 is one point
    assert [f["finding"] for f in report["findings"]]  # each finding has a verdict, significant or not
    assert all(f["verdict"] for f in report["findings"])


def test_every_study_episode_names_the_checkpoint_that_drove_it(reference):
    """An episode of round k >= 1 records the checkpoint of its arm's round k-1 (the one that round
    rolled out); a demo (round 0, the batched arm's round) records none."""
    report = reference.report()
    trained = {(r["arm"], r["round"]): r["checkpoint_id"] for r in report["rows"]}
    arm_of = {exp_id: arm for arm, exp_id in report["experiments"].items()}
    db = Database(reference.url)
    try:
        with db.session() as s:
            rows = s.execute(select(Round.experiment_id, Round.index, Episode.id, Episode.policy_checkpoint_id)
                             .join(Round, Episode.round_id == Round.id)).all()
    finally:
        db.dispose()
    driven: dict[tuple[str, int], set[int | None]] = {}
    for experiment_id, index, episode_id, checkpoint_id in rows:
        assert experiment_id in arm_of, f"episode {episode_id} is in experiment {experiment_id}, of no arm"
        driven.setdefault((arm_of[experiment_id], index), set()).add(checkpoint_id)
    assert driven.pop(("round-0", 0)) == {None}  # the shared demos
    rolled_out = [(arm, k) for arm in QUICK.arms if arm != "batched" for k in range(1, QUICK.last_round(arm) + 1)]
    assert sorted(k for k in driven if k[0] != "batched") == sorted(rolled_out)  # every such round collected
    for (arm, k), ids in driven.items():
        expected = {None} if arm == "batched" else {trained[arm, k - 1]}
        assert ids == expected, (arm, k, ids, expected)


def _episodes(url: str) -> list[dict]:
    db = Database(url)
    try:
        with db.session() as s:
            rows = s.execute(select(Episode.status, Episode.outcome, Round.index, Experiment.name)
                             .join(Round, Episode.round_id == Round.id)
                             .join(Experiment, Round.experiment_id == Experiment.id)).all()
        return [{"status": st, "outcome": o, "round": k, "experiment": n} for st, o, k, n in rows]
    except Exception:  # noqa: BLE001 - the study's first transaction may not have committed yet
        return []
    finally:
        db.dispose()


def _mid_round_episode(url: str) -> bool:
    """An episode of a round after round 0 is being recorded while another of its round is done."""
    eps = _episodes(url)
    recording = {(e["experiment"], e["round"]) for e in eps if e["status"] == EpisodeStatus.RECORDING
                 and e["round"] >= 1}
    return any(e["outcome"] is not None and (e["experiment"], e["round"]) in recording for e in eps)


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


def _kill_group(pgid: int) -> None:
    """Whatever is left of a study run (its own session) is killed."""
    if not _group_gone(pgid):
        os.killpg(pgid, signal.SIGKILL)


def test_a_study_killed_mid_episode_resumes_to_the_uninterrupted_report(reference, tmp_path):
    run = Run(tmp_path / "killed")
    hold = run.root / "held"
    study = run.start("--jobs", "1", hold=hold)
    try:
        wait_until(lambda: hold.exists() or study.poll() is not None, timeout=RUN_TIMEOUT_S,
                   what="the study to hold at the second episode of a round after round 0", every=0.5)
        assert study.poll() is None, (run.root / "killed.log").read_text()[-3000:]
        assert _mid_round_episode(run.url)  # held with an episode recording, another of its round done
        study.send_signal(signal.SIGKILL)
        study.wait(timeout=30)
        # nothing of the study goes on without it: its step processes die with it
        wait_until(lambda: _group_gone(study.pid), timeout=30, what="the killed study's processes to exit")
    finally:
        _kill_group(study.pid)
    assert not (run.out / REPORT_JSON).exists()
    assert sum(e["status"] == EpisodeStatus.RECORDING for e in _episodes(run.url)) == 1

    resumed = run.run("--resume", "--jobs", "1")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert _without_ids(run.report()) == _without_ids(reference.report())

    db = Database(run.url)
    try:
        with db.session() as s:
            killed = s.scalars(select(Episode).where(Episode.outcome.is_(None))).all()
            assert [e.status for e in killed] == [EpisodeStatus.INCOMPLETE]  # recovered, out of every snapshot
            redone = s.scalars(select(Episode).where(Episode.round_id == killed[0].round_id,
                                                     Episode.seed == killed[0].seed)).all()
            assert len(redone) == 2 and redone[-1].status == EpisodeStatus.COMPLETE  # its seed run again
            for rnd in s.scalars(select(Round)).all():
                eps = s.scalars(select(Episode).where(Episode.round_id == rnd.id,
                                                      Episode.outcome.is_not(None))).all()
                charged = sum(episode_accounting(e.mode, length=e.length, human_frames=e.human_frames,
                                                 intervened=e.intervened, success=e.outcome == Outcome.SUCCESS
                                                 ).charged for e in eps)
                assert budget.ledger_total(s, rnd.id) == rnd.charged == charged, f"round {rnd.index} (id {rnd.id})"
            assert s.scalar(select(func.count()).select_from(BudgetEntry)
                            .where(BudgetEntry.episode_id == killed[0].id)) == 0  # the killed episode: no charge
    finally:
        db.dispose()

    again = run.run()
    assert again.returncode == 1 and "--resume" in again.stderr
