"""The supervisor's full-width page in headless Chromium, at 1400x900 and 1920x1080.

The data: the dashboard's two-round history (built through the repositories) with a failed
training job and a study, and three stations: the live stack's sim station (idle), a second live
sim station running an episode under a policy too slow for its chunks (its loop stalls: the
station is in trouble), and a registered station that is not live.
"""

from __future__ import annotations

import time

import pytest

from rac_core.evaluation import wilson_interval
from rac_core.sim import SimBackend, SimConfig
from rac_core.vocabulary import EpisodeMode, JobStatus, Protocol, RoundStatus
from server.station.service import StationService
from storage.repositories import budget, experiments, jobs, stations, tasks
from storage.repositories.snapshots import ROUND0_FROM
from tests.waiting import wait_until
from tests.webui.conftest import SwayPolicy, sign_in
from tests.webui.history import HUMAN, SUCCESSES, TRIALS, build_history

pytestmark = [pytest.mark.slow, pytest.mark.browser]

JOB_ERROR = "CUDA out of memory while training round 1 <of dash-exp>: tried to allocate 2.0 GiB"
VIEWPORTS = ({"width": 1400, "height": 900}, {"width": 1920, "height": 1080})


class SlowPolicy(SwayPolicy):
    """The sway policy, taking longer to infer than its chunk lasts: the loop stalls."""

    def infer(self, observation):
        time.sleep(0.25)  # a chunk of 8 lasts 133 ms at 60 Hz
        return super().infer(observation)


@pytest.fixture(scope="module")
def campaign(stack):
    """History, a failed job, a study, a stalling live station and an offline one."""
    db = stack.db
    history = build_history(db)
    with db.session() as s:
        job = jobs.enqueue_job(s, experiment_id=history.experiment_id, config={})
        job.status, job.error = JobStatus.FAILED, JOB_ERROR
        task = tasks.create_task(s, name="study-task", subtasks=["a", "b", "c"])
        base = experiments.create_experiment(s, name="s1/round-0", task_id=task.id, protocol=Protocol.RAC,
                                             round_budget=1000, num_rounds=2,
                                             config={"study": "s1", "arm": "round-0"})
        arm = experiments.create_experiment(s, name="s1/rac", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=1000, num_rounds=2,
                                            config={"study": "s1", "arm": "rac", ROUND0_FROM: base.id})
        for exp in (base, arm):
            rnd = budget.open_round(s, exp.id)
            budget.set_round_status(s, rnd.id, RoundStatus.TRAINED, expect=RoundStatus.COLLECTING)
        budget.open_round(s, arm.id)
        slow_row = stations.create_station(s, name="sim-slow")
        offline = stations.create_station(s, name="robot-2", backend="robot")
        job_id, slow_id, offline_id = job.id, slow_row.id, offline.id
    backend = SimBackend(SimConfig(cameras=("overhead",), image_size=(64, 64)))
    policy = SlowPolicy()
    slow = StationService(slow_id, db, stack.store, backend, policy_for=lambda _e: policy, max_episode_s=600.0)
    stack.manager.add(slow)
    episode = slow.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None, seed=5)
    return {"history": history, "job_id": job_id, "slow": slow_id, "offline": offline_id, "episode": episode}


def open_page(browser, stack, token: str, viewport: dict):
    page = browser.new_page(viewport=viewport)
    page.goto(f"{stack.api_url}/supervisor?refresh=1000#token={token}")
    return page


def card(page, kind: str, ident) -> object:
    return page.locator(f"[data-{kind}='{ident}']")


def test_every_section_with_its_numbers_at_both_sizes(stack, browser, campaign, artifacts):
    history = campaign["history"]
    with stack.db.session() as s:
        summaries = [budget.budget_summary(s, r.id) for r in experiments.get_experiment(s, history.experiment_id).rounds]
    success = wilson_interval(SUCCESSES[1], TRIALS)
    want_success = f"{100 * success.estimate:.0f}% [{100 * success.low:.0f}–{100 * success.high:.0f}]"
    for viewport in VIEWPORTS:
        page = open_page(browser, stack, stack.world.supervisor_token, viewport)
        try:
            exp = card(page, "experiment", history.experiment_id)
            exp.wait_for(timeout=60_000)
            assert page.locator("#who").inner_text() == "sup (supervisor)"
            assert "#token" not in page.url  # the token left the address bar at once
            # rounds: budget used, episodes by outcome, composition demo / recovery / correction
            for summary, rnd in zip(summaries, (0, 1), strict=True):
                row = exp.locator(f"[data-round='{rnd}']")
                assert row.locator("[data-field=budget]").inner_text() == f"{summary.charged} / {summary.budget}"
            r1 = exp.locator("[data-round='1']")
            assert r1.locator("[data-field=outcomes]").inner_text() == "0 ✓ · 4 ✗ · 1 excluded"
            assert r1.locator("[data-field=composition]").inner_text() == f"0 / {3 * HUMAN[0]} / {3 * HUMAN[1]}"
            # jobs: the failed one says why, in full
            assert exp.locator(f"[data-job='{campaign['job_id']}'] .status-failed").inner_text() == "failed"
            assert exp.locator(f"[data-job-error='{campaign['job_id']}']").inner_text() == JOB_ERROR
            # evaluations with intervals
            evals = exp.locator("[data-eval] [data-field=success]").all_inner_texts()
            assert evals[-1] == want_success
            # the study's progress
            assert card(page, "study", "s1").locator("[data-field=study-progress]").inner_text() == "2 / 4"
            # stations: live and idle, in trouble (stalling), offline; the operator of each
            idle = card(page, "station", stack.world.station_id)
            assert idle.get_attribute("data-live") == "true" and "op" in idle.inner_text()
            slow = card(page, "station", campaign["slow"])
            wait_until(lambda: slow.get_attribute("data-trouble") == "true", 60, "the stalling station to stand out",
                       every=0.2)
            assert "POLICY" in slow.inner_text() and "TROUBLE" in slow.inner_text()
            assert int(slow.locator("[data-field=stalls]").inner_text()) > 0
            assert "stalled ticks in the last minute" in slow.inner_text()
            offline = card(page, "station", campaign["offline"])
            assert offline.get_attribute("data-live") == "false" and "offline" in offline.inner_text()
            # live without reloading: the running episode's timer moves on
            first = slow.locator("[data-field=timer]").inner_text()
            wait_until(lambda: slow.locator("[data-field=timer]").inner_text() != first, 30, "the timer to move", every=0.2)
            # the figures fill the width
            width = page.evaluate("document.getElementById('fig-profile').clientWidth")
            assert width > 0.9 * viewport["width"] - 60
            assert page.locator("#admin").is_hidden()  # a supervisor sees no users or tokens
            page.screenshot(path=str(artifacts / f"supervisor-{viewport['width']}x{viewport['height']}.png"),
                            full_page=True)
        finally:
            page.close()


def test_downloads_png_and_csv(stack, browser, campaign, tmp_path):
    page = open_page(browser, stack, stack.world.supervisor_token, {"width": 1400, "height": 900})
    try:
        card(page, "experiment", campaign["history"].experiment_id).wait_for(timeout=60_000)
        with page.expect_download() as png:
            page.get_by_role("button", name="Success PNG").click()
        path = tmp_path / "success.png"
        png.value.save_as(path)
        assert path.read_bytes()[:4] == b"\x89PNG" and png.value.suggested_filename == "success.png"
        with page.expect_download() as csv:
            page.get_by_role("button", name="Scaling CSV").click()
        csv.value.save_as(tmp_path / "scaling.csv")
        lines = (tmp_path / "scaling.csv").read_text().splitlines()
        assert lines[0].startswith("experiment,round,human_frames,trials,success")
        assert any(line.startswith(f"dash-exp,1,") and f",{TRIALS},{SUCCESSES[1] / TRIALS}," in line for line in lines)
    finally:
        page.close()


def test_an_operator_is_refused(stack, browser, campaign, artifacts):
    page = open_page(browser, stack, stack.world.operator_token, {"width": 1400, "height": 900})
    try:
        refused = page.locator("#refused")
        refused.wait_for(timeout=60_000)
        assert "needs the supervisor role" in refused.inner_text()
        assert page.locator("#main").is_hidden() and page.locator("[data-experiment]").count() == 0
        page.screenshot(path=str(artifacts / "supervisor-operator-refused.png"))
    finally:
        page.close()


def test_an_admin_also_sees_users_and_tokens(stack, browser, campaign, artifacts):
    page = open_page(browser, stack, stack.settings.admin_token, {"width": 1920, "height": 1080})
    try:
        page.locator("#admin").wait_for(timeout=60_000)
        users = page.locator("#users-table").inner_text()
        assert "op" in users and "sup" in users and "supervisor" in users
        tokens = page.locator("#tokens-table").inner_text()
        assert stack.world.operator_token not in page.content() and stack.world.supervisor_token not in page.content()
        assert tokens.count("active") >= 3
    finally:
        page.close()


def test_one_click_from_the_console_and_back(stack, browser, campaign):
    from playwright.sync_api import Error as PlaywrightError

    context = browser.new_context(viewport={"width": 1400, "height": 900})
    console = context.new_page()
    try:
        sign_in(console, stack.console_url, stack.world.supervisor_token)
        tab = console.get_by_role("tab", name="Dashboard")
        tab.wait_for(timeout=60_000)
        tab.click(force=True)
        link = console.locator("#rac-supervisor-link")
        link.wait_for(timeout=30_000)
        with context.expect_page() as opened:
            link.click()
        page = opened.value
        card(page, "experiment", campaign["history"].experiment_id).wait_for(timeout=60_000)
        assert page.locator("#who").inner_text() == "sup (supervisor)"  # signed in by the link
        back = page.locator("#to-console")
        assert back.get_attribute("href") == stack.console_url
        with page.expect_event("close"):
            try:
                back.click()  # the page closes: the console's own tab, still signed in, is in front
            except PlaywrightError:  # it closed before the click was done (a slow machine): what we wait for
                pass
        assert console.get_by_role("tab", name="Dashboard").is_visible()
    finally:
        context.close()


def test_a_change_in_the_database_shows_without_reloading(stack, browser, campaign):
    from storage.repositories import episodes

    history = campaign["history"]
    page = open_page(browser, stack, stack.world.supervisor_token, {"width": 1400, "height": 900})
    try:
        outcomes = card(page, "experiment", history.experiment_id).locator("[data-round='1'] [data-field=outcomes]")
        outcomes.wait_for(timeout=60_000)
        assert outcomes.inner_text() == "0 ✓ · 4 ✗ · 1 excluded"
        other = card(page, "experiment", stack.world.experiment_id)
        other.evaluate("el => { el.dataset.probe = 'untouched'; }")  # marks this element, and its redraw
        with stack.db.session() as s:
            episodes.include_episode(s, history.excluded_episode)
        try:
            wait_until(lambda: outcomes.inner_text() == "0 ✓ · 4 ✗", 30, "the included episode to show", every=0.2)
            assert other.get_attribute("data-probe") == "untouched"  # an unchanged experiment is not redrawn
        finally:
            with stack.db.session() as s:
                episodes.exclude_episode(s, history.excluded_episode, reason="operator dropped the headset")
    finally:
        page.close()


def _drawn(page, canvas: str):
    return page.evaluate(f"window.racSupervisor.studyFigures[{canvas!r}] || null")


def _points(series: dict, key: str = "y") -> list:
    return [p[key] for p in series["points"]]


def _check_study_figures(page, report: dict) -> None:
    """Every canvas of the Studies section shows the numbers of report.figures.<name>.data."""
    data = {name: fig["data"] for name, fig in report["figures"].items()}
    for canvas, key in (("study-scaling-success", "success"), ("study-scaling-progress", "progress")):
        series = {s["label"]: s for s in _drawn(page, canvas)["series"]}
        assert set(series) == set(data["scaling"])
        for arm, s in data["scaling"].items():
            assert [p["x"] for p in series[arm]["points"]] == s["human_frames"]
            assert _points(series[arm]) == s[key]
            if key == "success":  # the 95% band, as stored (progress is clipped to 0..sub-tasks)
                assert _points(series[arm], "lo") == s["success_low"] and _points(series[arm], "hi") == s["success_high"]
    profiles = {s["label"]: _points(s) for s in _drawn(page, "study-profiles")["series"]}
    assert profiles == {f"{arm} · round {k}": shares for k, arms in data["profiles"].items()
                        for arm, shares in arms.items()}
    comp = _drawn(page, "study-composition")
    assert comp["groups"] == [f"{arm} r{k}" for arm, s in data["composition"].items() for k in s["round"]]
    assert comp["series"][0]["values"] == [v for s in data["composition"].values() for v in s["recovery_frames"]]
    assert comp["series"][1]["values"] == [v for s in data["composition"].values() for v in s["correction_frames"]]
    rule2 = {s["label"]: _points(s) for s in _drawn(page, "study-rule2")["series"]}
    assert rule2 == {arm: s["success"] for arm, s in data["rule2_ablation"].items()}
    fit = data["recoveries_vs_success"]
    scatter = _drawn(page, "study-recoveries")
    dots = [(p["x"], p["y"]) for s in scatter["series"] if s["label"] != "fitted line" for p in s["points"]]
    assert sorted(dots) == sorted((p["recoveries"], p["success"]) for p in fit["points"])
    if fit["slope"] is not None:
        [line] = [s for s in scatter["series"] if s["label"] == "fitted line"]
        assert all(abs(p["y"] - (fit["intercept"] + fit["slope"] * p["x"])) < 1e-9 for p in line["points"])
        if fit["r"] is not None:
            assert f"r = {fit['r']:.2f}" in scatter["title"]
    lengths = _drawn(page, "study-lengths")
    assert len(lengths["groups"]) == len(data["lengths"]["edges"]) - 1
    assert [s["values"] for s in lengths["series"]] == [h[k] for h in data["lengths"]["arms"].values()
                                                        for k in ("all", "successful")]


def test_a_studys_figures_and_findings_come_from_the_db_and_fill_in_as_it_runs(stack, browser, campaign,
                                                                                tmp_path, artifacts):
    from server.study import write_progress, write_report
    from server.study.runner import ARMS_DIR
    from storage.repositories import studies
    from tests.server.study_seed import CONFIG, seed_study

    study = seed_study(stack.db.url, tmp_path)
    later = ("batched", "rac_rule2_only")  # not started yet: their steps are not committed
    for arm in later:
        (study.out / ARMS_DIR / f"{arm}.json").rename(tmp_path / f"{arm}.json")
    running = write_progress(study)
    page = open_page(browser, stack, stack.world.supervisor_token, {"width": 1920, "height": 1080})
    try:
        state = page.locator("#study-state")
        # written but never beat (a study killed before its first heartbeat): stopped, with how to resume
        wait_until(lambda: state.get_attribute("data-state") == "stopped", 60, "the stopped study to show", every=0.2)
        assert "rac study run --resume" in state.inner_text()
        with stack.db.session() as s:
            studies.beat(s, CONFIG.name)
        wait_until(lambda: state.get_attribute("data-state") == "running", 30, "the beating study to show as running",
                   every=0.2)
        assert "running" in state.inner_text() and "last heartbeat" in state.inner_text()
        assert page.locator("#study-pick").input_value() == CONFIG.name
        _check_study_figures(page, running)
        started = set(CONFIG.arms) - set(later)  # hg_dagger, rac and the dagger oracle
        assert {s["label"] for s in _drawn(page, "study-scaling-success")["series"]} == started
        verdicts = page.locator("#study-findings [data-field=verdict]").all_inner_texts()
        assert verdicts == [f["verdict"] for f in running["findings"]]
        assert page.locator("[data-study-row]").count() == len(running["rows"])
        fetches = page.evaluate("window.racSupervisor.studyFetches")
        # the other arms finish: the page draws the final report without reloading
        for arm in later:
            (tmp_path / f"{arm}.json").rename(study.out / ARMS_DIR / f"{arm}.json")
        final = write_report(study)
        wait_until(lambda: "complete" in state.inner_text(), 30, "the final report to show", every=0.2)
        wait_until(lambda: len(_drawn(page, "study-scaling-success")["series"]) == len(CONFIG.arms), 10,
                   "every arm to be drawn", every=0.2)
        _check_study_figures(page, final)
        findings = page.locator("#study-findings [data-finding]")
        assert findings.count() == len(final["findings"])
        for i, f in enumerate(final["findings"]):
            row = findings.nth(i)
            assert row.locator("td").first.inner_text() == f["finding"]
            assert row.locator("[data-field=verdict]").inner_text() == f["verdict"]
            # the p the verdict rests on (none for the descriptive ratio finding)
            assert row.locator("[data-field=p]").inner_text() == ("–" if f.get("p") is None else f"{f['p']:.3f}")
        rac_last = next(r for r in final["rows"] if r["arm"] == "rac" and r["round"] == CONFIG.rounds)
        assert page.locator(f"[data-study-row='rac-{CONFIG.rounds}'] [data-field=success]").inner_text() == (
            f"{rac_last['success']:.2f} [{rac_last['success_low']:.2f}, {rac_last['success_high']:.2f}]")
        # an unchanged report is not fetched again
        updates = page.evaluate("window.racSupervisor.updates")
        wait_until(lambda: page.evaluate("window.racSupervisor.updates") >= updates + 2, 30, "two more polls",
                   every=0.2)
        assert page.evaluate("window.racSupervisor.studyFetches") == fetches + 1
        with page.expect_download() as csv:  # the table's numbers, as the report holds them
            page.get_by_role("button", name="Study table CSV").click()
        csv.value.save_as(tmp_path / "study.csv")
        lines = (tmp_path / "study.csv").read_text().splitlines()
        assert lines[0].startswith("arm,round,human_frames,trials,success,success_low,success_high")
        assert len(lines) == 1 + len(final["rows"])
        rac_line = [line for line in lines if line.startswith(f"rac,{CONFIG.rounds},")]  # rows in the report's order
        assert len(rac_line) == 1 and rac_line[0].startswith(
            f"rac,{CONFIG.rounds},{rac_last['human_frames']},{CONFIG.trials},{rac_last['success']},")
        page.locator("#study-report").screenshot(path=str(artifacts / "supervisor-study.png"))
    finally:
        page.close()
