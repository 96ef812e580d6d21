"""The dashboard's figures and the numbers behind them, from rows built through the repositories."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.vocabulary import EpisodeMode, Outcome
from storage.repositories import jobs
from tests.webui.history import (
    DEMO_FRAMES,
    EXCLUDED_HUMAN,
    HUMAN,
    SUCCESSES,
    TRAIN_STEPS,
    TRIALS,
    build_history,
    build_one_round,
)
from rac_core.evaluation import mean_interval, wilson_interval
from webui.dashboard import (
    learning_curve,
    loss_points,
    plot_composition,
    plot_learning_curve,
    plot_losses,
    plot_scatter,
    png_to_rgb,
    recovery_scatter,
    segment_composition,
)


def test_learning_curve_counts_the_cumulative_human_frames_spent_excluded_episodes_too(sqlite_db):
    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        points = learning_curve(s, h.experiment_id)
    assert [p.round_index for p in points] == [0, 1]
    # round 0: two demos; round 1 adds three interventions' human frames and the excluded one's:
    # leaving an episode out of training does not give the operator's time back
    assert [p.human_frames for p in points] == [2 * DEMO_FRAMES, 2 * DEMO_FRAMES + 3 * sum(HUMAN) + EXCLUDED_HUMAN]
    for p in points:
        k = SUCCESSES[p.round_index]
        assert p.trials == TRIALS and p.success_rate == k / TRIALS
        success = wilson_interval(k, TRIALS)
        assert (p.success_lo, p.success_hi) == pytest.approx((success.low, success.high))
        assert p.progress_lo <= p.mean_progress <= p.progress_hi


def test_the_curve_shows_the_intervals_the_evaluator_reports(sqlite_db):
    # one implementation: the dashboard's progress interval is the evaluator's Student-t one (the
    # dashboard once drew a normal-z interval, narrower for the same trials)
    from storage.repositories import evaluations

    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        points = learning_curve(s, h.experiment_id)
        evs = sorted(evaluations.list_evaluations(s, offset=0, limit=500, experiment_id=h.experiment_id).items,
                     key=lambda ev: ev.id)  # one per round, in round order
        progress = [[float(t.progress) for t in evaluations.get_evaluation(s, ev.id).trials] for ev in evs]
    assert len(points) == len(progress) == 2
    for p, values in zip(points, progress, strict=True):
        want = mean_interval(values)
        assert (p.mean_progress, p.progress_lo, p.progress_hi) == pytest.approx((want.estimate, want.low, want.high))
        normal_half = 1.96 * np.std(values, ddof=1) / np.sqrt(len(values))
        assert p.progress_hi - p.mean_progress >= normal_half  # t is wider than z at small n

def test_segment_composition_prefers_the_operators_labels(sqlite_db):
    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        comp = segment_composition(s, h.experiment_id)
    assert comp[0] == {"recovery": 0, "correction": 0, "demo": 2 * DEMO_FRAMES}
    assert comp[1] == {"recovery": 3 * HUMAN[0], "correction": 3 * HUMAN[1], "demo": 0}


def test_recovery_scatter_has_every_trial(sqlite_db):
    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        trials = recovery_scatter(s, h.experiment_id)
    assert len(trials) == 2 * TRIALS
    assert sum(ok for _, ok, _ in trials) == sum(SUCCESSES.values())


def test_the_loss_chart_has_every_loss_a_real_training_job_logged(sqlite_db):
    h = build_history(sqlite_db)  # its round 0 job is trained by the worker, a loss logged each step
    with sqlite_db.session() as s:
        logged = jobs.get_job(s, h.job_id).progress["loss_curve"]
        points = loss_points(jobs.get_job(s, h.job_id).progress)
    assert len(points) == TRAIN_STEPS and [step for step, _ in points] == [float(k) for k in range(1, TRAIN_STEPS + 1)]
    assert points == [(float(k), float(v)) for k, v in logged]


def test_loss_points_read_the_curve_or_the_latest_values():
    assert loss_points({"loss_curve": [[0, 1.0], [10, float("nan")], [20, 0.5], ["x", 1]]}) == [(0.0, 1.0),
                                                                                               (20.0, 0.5)]
    assert loss_points({"step": 5, "loss": 0.25}) == [(5.0, 0.25)]
    assert loss_points({"step": 5}) == []
    assert loss_points({}) == []


def test_figures_are_pngs_with_something_drawn(sqlite_db):
    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        figures = {
            "curve": plot_learning_curve(learning_curve(s, h.experiment_id), "t"),
            "composition": plot_composition(segment_composition(s, h.experiment_id), "t"),
            "scatter": plot_scatter(recovery_scatter(s, h.experiment_id), "t"),
            "losses": plot_losses({1: [(0.0, 1.0), (10.0, 0.5), (20.0, 0.3)]}, "t"),
        }
    for name, png in figures.items():
        assert png[:8] == b"\x89PNG\r\n\x1a\n", name
        image = png_to_rgb(png)
        assert image.shape == (360, 600, 3), name
        coloured = np.abs(image.astype(int) - image.mean(axis=2, keepdims=True)).max(axis=2) > 40
        assert coloured.sum() > 200, f"{name}: no coloured data drawn"


def test_names_and_reasons_are_shown_as_text_not_markup(sqlite_db, tmp_path):
    # viser's markdown passes raw HTML through: a name or a curation reason must not become markup
    from types import SimpleNamespace

    import viser

    from storage.framestore import FrameStore
    from storage.repositories import episodes
    from webui.dashboard import DashboardView
    from webui.live import free_port

    h = build_history(sqlite_db, name="<img src=x onerror=alert(1)>")
    with sqlite_db.session() as s:
        victim = next(e for e in episodes.list_episodes(s, experiment_id=h.experiment_id).items if not e.excluded)
        episodes.exclude_episode(s, victim.id, reason="<b>shaky</b> arm")
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = DashboardView(SimpleNamespace(gui=server.gui), sqlite_db, FrameStore(tmp_path / "frames"))
        view.refresh(force=True)
        assert "&lt;img src=x onerror=alert(1)&gt;" in view.overview.content and "<img" not in view.overview.content
        view.episode.value = next(o for o in view.episode.options if o.startswith(f"{victim.id}:"))
        view.show_episode()
        assert "excluded: &lt;b&gt;shaky&lt;/b&gt; arm" in view.episode_info.content
    finally:
        server.stop()


def _milestone_evaluation(db, experiment_id: int, furthest) -> int:
    from storage.repositories import checkpoints, evaluations, experiments

    with db.session() as s:
        rnd = experiments.get_experiment(s, experiment_id).rounds[-1]
        ckpt = checkpoints.create_checkpoint(s, experiment_id=experiment_id, round_id=rnd.id, path="ckpt-ms.pt")
        ev = evaluations.create_evaluation(s, checkpoint_id=ckpt.id, num_trials=len(furthest), seed=7)
        for i, f in enumerate(furthest):
            evaluations.add_trial(s, ev.id, seed=7 + i, progress=0, success=False, length=100, milestone=f)
        return ev.id


def test_milestone_rates_per_evaluation_from_its_trials(sqlite_db):
    from rac_core.evaluation import wilson_interval as wilson
    from rac_core.sim.milestones import MILESTONES
    from webui.dashboard import evaluation_milestones, milestone_table

    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        assert evaluation_milestones(s, h.experiment_id) == []  # no trial tracked a milestone yet
    assert milestone_table([]) == "no evaluation with milestones yet"
    ev_id = _milestone_evaluation(sqlite_db, h.experiment_id, [-1, 1, 3, 3, None])
    with sqlite_db.session() as s:
        (row,) = evaluation_milestones(s, h.experiment_id)
    assert (row.evaluation_id, row.round_index, row.status, row.trials) == (ev_id, 1, "running", 4)
    assert list(row.rates) == list(MILESTONES)
    assert row.rates["socket_at_assembly"] == wilson(3, 4) and row.rates["block_over_socket"] == wilson(2, 4)
    assert row.rates["block_seated"].estimate == 0.0
    table = milestone_table([row])
    lines = table.splitlines()
    assert lines[0] == f"| milestone | eval {ev_id} · round 1 (running) · n=4 |"
    assert len(lines) == 2 + len(MILESTONES)
    assert lines[2].startswith("| socket_held | 75% (") and lines[-1].startswith("| workpiece_released | 0% (0–")


def test_the_dashboard_shows_milestone_rates_and_an_episodes_milestone(sqlite_db, tmp_path):
    from types import SimpleNamespace

    import viser

    from storage.framestore import FrameStore
    from storage.repositories import budget
    from webui.dashboard import DashboardView
    from webui.live import free_port

    h = build_history(sqlite_db, name="<b>ms</b>")
    _milestone_evaluation(sqlite_db, h.experiment_id, [0, 5])
    with sqlite_db.session() as s:
        rnd_id = budget.open_round(s, h.experiment_id).id
        ep = budget.start_episode(s, rnd_id, mode=EpisodeMode.INTERVENTION, seed=9)
        budget.finish_episode(s, ep.id, outcome=Outcome.FAILURE, progress=1, length=10, human_frames=5,
                              intervened=True, milestone=7)
        ep_id = ep.id
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = DashboardView(SimpleNamespace(gui=server.gui), sqlite_db, FrameStore(tmp_path / "frames"))
        view.refresh(force=True)
        assert "| block_released | 50% (" in view.milestones.content and "<b>" not in view.milestones.content
        view.episode.value = next(o for o in view.episode.options if o.startswith(f"{ep_id}:"))
        view.show_episode()
        assert "progress 1, milestone cap_over_block," in view.episode_info.content
    finally:
        server.stop()


def test_one_evaluated_round_reads_on_its_axes(sqlite_db):
    """One round evaluated at success 0 [0, 0.28] and progress 0: the axis reads as numbers, the
    interval is drawn, and progress 0 sits on the axis."""
    from matplotlib.container import ErrorbarContainer

    from webui.dashboard import learning_curve_figure

    exp_id = build_one_round(sqlite_db)
    with sqlite_db.session() as s:
        points = learning_curve(s, exp_id)
    assert [(p.human_frames, p.success_rate, p.mean_progress) for p in points] == [(4600, 0.0, 0.0)]
    fig = learning_curve_figure(points, "t", subtasks=3)
    success_ax, progress_ax = fig.axes
    labels = [t.get_text() for t in success_ax.get_xticklabels()]
    assert len(set(labels)) == len(labels) >= 3, labels  # not "4.6k" five times
    lo, hi = success_ax.get_xlim()
    assert lo == 0 and 4600 < hi <= 10_000
    assert progress_ax.get_ylim() == (0.0, 3.0)  # 0.00 on the axis, not at half height
    whiskers = [c for c in success_ax.containers if isinstance(c, ErrorbarContainer)]
    (segment,) = whiskers[0].lines[2][0].get_segments()
    assert segment[:, 1] == pytest.approx([0.0, wilson_interval(0, TRIALS).high])  # the [0, 0.28] interval
    assert wilson_interval(0, TRIALS).high == pytest.approx(0.28, abs=0.01)
