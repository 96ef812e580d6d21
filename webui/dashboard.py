"""The supervisor dashboard: rounds and budgets, training losses, learning curves, curation.

The figures follow the paper's analyses: per round, the success rate (95% Wilson interval) and the
mean progress (95% Student-t interval) of the round's evaluated policy against the cumulative human
frames collected up to that round; the recovery / correction composition of each round's
intervention data; the scatter of self-recoveries per rollout against success (test-time
scaling); and, per evaluation, its milestone rates: the share of trials that got at least as far
as each milestone of ``rac_core.sim.milestones`` (95% Wilson interval), where learning shows
before it shows in sub-task success. Figures are rendered with matplotlib to PNG, shown as images
and downloadable as PNG.

The data functions (``learning_curve``, ``segment_composition`` ...) live in ``server.training.curves``,
shared with the full-width supervisor page (``server.api.routes.supervisor``).
"""

from __future__ import annotations

import html
import io
import threading
from functools import partial
from typing import Any
from urllib.parse import quote

import numpy as np

from rac_core.budget import round_label
from rac_core.errors import RacError
from rac_core.vocabulary import EvaluationStatus, JobStatus
from server.training.curves import (  # noqa: F401  (re-exported: the dashboard's data functions live there)
    CurvePoint,
    EvaluationMilestones,
    _finite,
    _page,
    curve_axis,
    evaluation_milestones,
    learning_curve,
    loss_points,
    milestone_names,
    recovery_scatter,
    segment_composition,
)
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget as budget_repo
from storage.repositories import episodes as episodes_repo
from storage.repositories import experiments as experiments_repo
from storage.repositories import jobs as jobs_repo
from storage.repositories import segments as segments_repo

MILESTONE_COLUMNS = 8  # evaluations shown side by side in the milestone table (the newest)


def milestone_table(rows: list[EvaluationMilestones], columns: int = MILESTONE_COLUMNS) -> str:
    """Markdown table: one row per milestone, one column per evaluation (the newest ``columns``),
    each cell the rate in percent with its 95% interval; text is escaped (markdown passes HTML)."""
    if not rows:
        return "no evaluation with milestones yet"
    shown = rows[-columns:]
    names = list(shown[-1].rates)
    head = ["milestone"] + [
        html.escape(f"eval {r.evaluation_id}" + (f" · round {r.round_index}" if r.round_index is not None else "")
                    + (f" ({r.status})" if r.status != EvaluationStatus.COMPLETE.value else "")
                    + f" · n={r.trials}")
        for r in shown
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        cells = [html.escape(name)]
        for r in shown:
            iv = r.rates.get(name)
            cells.append("-" if iv is None else f"{100 * iv.estimate:.0f}% ({100 * iv.low:.0f}–{100 * iv.high:.0f})")
        lines.append("| " + " | ".join(cells) + " |")
    note = f"\n\nnewest {len(shown)} of {len(rows)} evaluations" if len(rows) > len(shown) else ""
    return "\n".join(lines) + note




# -- figures -------------------------------------------------------------------------------------


def _figure(width: float = 6.0, height: float = 3.6):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100)


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def png_to_rgb(png: bytes) -> np.ndarray:
    """Decode PNG bytes to an RGB uint8 image."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def learning_curve_figure(points: list[CurvePoint], title: str, subtasks: int | None = None):
    """The figure of :func:`plot_learning_curve` (its axes: success [0, 1], progress [0, sub-tasks],
    cumulative human frames on ``server.training.curves.curve_axis``)."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    if points:
        x = np.array([p.human_frames for p in points], dtype=float)
        s = np.array([p.success_rate for p in points])
        lo, hi = np.array([p.success_lo for p in points]), np.array([p.success_hi for p in points])
        ax.fill_between(x, lo, hi, alpha=0.25, color="tab:blue", label="95% Wilson")
        # whiskers too: a band over one round has no width
        ax.errorbar(x, s, yerr=np.clip([s - lo, hi - s], 0, None), fmt="o-", color="tab:blue", capsize=4,
                    label="success rate")
        ax2 = ax.twinx()
        m = np.array([p.mean_progress for p in points])
        plo, phi = np.array([p.progress_lo for p in points]), np.array([p.progress_hi for p in points])
        top = float(subtasks) if subtasks else max(1.0, float(np.nanmax(phi)))
        plo, phi = np.clip(plo, 0, top), np.clip(phi, 0, top)
        ax2.fill_between(x, plo, phi, alpha=0.2, color="tab:orange")
        ax2.errorbar(x, m, yerr=np.clip([m - plo, phi - m], 0, None), fmt="s--", color="tab:orange", capsize=4,
                     label="mean progress")
        ax2.set_ylim(0, top)  # progress 0 sits on the axis, not half-way up a range matplotlib guessed
        ax2.set_ylabel("mean progress (sub-tasks)")
        for p in points:
            ax.annotate(f"r{p.round_index}", (p.human_frames, p.success_rate), textcoords="offset points",
                        xytext=(4, 4), fontsize=8)
        ax.legend(loc="upper left", fontsize=8)
        ax2.legend(loc="lower right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no complete evaluation yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylim(0, 1)
    axis = curve_axis([p.human_frames for p in points])
    ax.set_xlim(axis.lo, axis.hi)
    ax.set_xticks([v for v, _ in axis.ticks], [label for _, label in axis.ticks])
    ax.set_xlabel("cumulative human frames")
    ax.set_ylabel("success rate")
    ax.set_title(title)
    return fig


def plot_learning_curve(points: list[CurvePoint], title: str, subtasks: int | None = None) -> bytes:
    """PNG: success rate and mean progress vs cumulative human frames, with 95% intervals."""
    return _png(learning_curve_figure(points, title, subtasks))


def plot_composition(composition: dict[int, dict[str, int]], title: str) -> bytes:
    """PNG: stacked bars of recovery / correction / demo frames per round."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    rounds = sorted(composition)
    bottom = np.zeros(len(rounds))
    for kind, colour in (("demo", "tab:gray"), ("recovery", "tab:red"), ("correction", "tab:green")):
        values = np.array([composition[r][kind] for r in rounds], dtype=float)
        ax.bar([str(r) for r in rounds], values, bottom=bottom, color=colour, label=kind)
        bottom += values
    ax.set_xlabel("round")
    ax.set_ylabel("frames")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _png(fig)


def plot_scatter(trials: list[tuple[int, bool, int]], title: str) -> bytes:
    """PNG: self-recoveries per rollout vs success, with the success rate per recovery count."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    if trials:
        rng = np.random.default_rng(0)
        rec = np.array([t[0] for t in trials], dtype=float)
        ok = np.array([t[1] for t in trials], dtype=float)
        ax.scatter(rec + rng.uniform(-0.1, 0.1, len(rec)), ok + rng.uniform(-0.04, 0.04, len(ok)), alpha=0.5,
                   label="trials")
        levels = sorted(set(rec.tolist()))
        ax.plot(levels, [ok[rec == v].mean() for v in levels], "k-o", label="success rate")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no evaluation trials yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("self-recoveries per rollout")
    ax.set_ylabel("success")
    ax.set_ylim(-0.15, 1.15)
    ax.set_title(title)
    return _png(fig)


def plot_losses(curves: dict[int, list[tuple[float, float]]], title: str) -> bytes:
    """PNG: training loss against step, one line per job."""
    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    drawn = False
    for job_id, pts in sorted(curves.items()):
        if pts:
            pts = sorted(pts)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], ".-", label=f"job {job_id}")
            drawn = True
    if drawn:
        ax.legend(fontsize=8)
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no training progress yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    return _png(fig)


# -- the viser tab ---------------------------------------------------------------------------------


def replay_gap(episode_id: int, frames: int, cameras: dict[str, Any]) -> str | None:
    """Why the replay of an episode shows no image (None when it has overhead images to show)."""
    if frames == 0:
        return f"episode {episode_id} has no recorded frames: nothing to replay"
    if "overhead" not in cameras:
        return (f"episode {episode_id} has {frames} frames but no camera images: it was recorded without "
                "cameras (rac collect --cameras none, or a station without cameras)")
    return None


class DashboardView:
    """One supervisor's dashboard tab (viser GUI of one client); :meth:`refresh` re-reads the DB."""

    PLOTS = ("learning_curve", "composition", "recoveries", "losses")

    def __init__(self, client: Any, db: Database, store: FrameStore, *, refresh_s: float = 3.0) -> None:
        self.client = client
        self.db = db
        self.store = store
        self.refresh_s = refresh_s  # seconds between database reads
        self._lock = threading.Lock()
        self._losses: dict[int, dict[float, float]] = {}  # job id -> step -> loss, polled live
        self._pngs: dict[str, bytes] = {}
        self._keys: dict[str, Any] = {}
        self.renders = 0  # figures rendered (for tests and the bench)
        gui = client.gui
        names = list(self._experiment_names()) or ["(none)"]
        # the newest experiment first: that is the one a supervisor is following
        self.experiment = gui.add_dropdown("Experiment", names, initial_value=names[-1])
        self.overview = gui.add_markdown("")
        self.bars = gui.add_markdown("")
        self.images: dict[str, Any] = {}
        blank = np.full((36, 60, 3), 255, np.uint8)
        for plot, label in zip(self.PLOTS, ("Success / progress vs human frames", "Segment composition",
                                            "Recoveries vs success", "Training loss"), strict=True):
            with gui.add_folder(label):
                self.images[plot] = gui.add_image(blank, label=label, format="png")
                button = gui.add_button(f"Download {plot}.png")
                button.on_click(lambda e, plot=plot: self.download(plot))
        with gui.add_folder("Milestones per evaluation"):
            self.milestones = gui.add_markdown("")
        with gui.add_folder("Episodes"):
            self.episode = gui.add_dropdown("Episode", ["(none)"])
            self.episode_info = gui.add_markdown("")
            self.frame = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self.replay = gui.add_image(blank, label="overhead (recorded)", format="jpeg")
            self._blank_replay = blank
            self.reason = gui.add_text("Exclude reason", initial_value="")
            self.exclude = gui.add_button("Exclude episode", color="red")
            self.include = gui.add_button("Include episode again")
        self.experiment.on_update(lambda e: self.refresh(force=True))
        self.episode.on_update(lambda e: self.show_episode())
        self.frame.on_update(lambda e: self.show_frame())
        self.exclude.on_click(lambda e: self._curate(exclude=True))
        self.include.on_click(lambda e: self._curate(exclude=False))

    def _experiment_names(self) -> dict[str, int]:
        with self.db.session() as session:
            return {f"{e.id}: {e.name}": e.id for e in _page(experiments_repo.list_experiments, session)}

    def _experiment_id(self) -> int | None:
        value = self.experiment.value
        try:
            return int(str(value).split(":", 1)[0])
        except ValueError:
            return None

    def download(self, plot: str) -> None:
        """Send the current figure to the browser as a PNG file."""
        png = self._pngs.get(plot)
        if png is not None:
            self.client.send_file_download(f"{plot}.png", png)

    def png(self, plot: str) -> bytes | None:
        """The PNG of a figure as last rendered."""
        return self._pngs.get(plot)

    def refresh(self, force: bool = False) -> None:
        """Re-read the database; re-render a figure only when its data changed."""
        with self._lock:
            names = self._experiment_names()
            options = list(names) or ["(none)"]
            if tuple(self.experiment.options) != tuple(options):
                current = self.experiment.value
                self.experiment.options = options
                if current in options:
                    self.experiment.value = current
            exp_id = self._experiment_id()
            if exp_id is None:
                return
            with self.db.session() as session:
                try:
                    exp = experiments_repo.get_experiment(session, exp_id)
                except RacError:
                    return
                title = html.escape(exp.name)  # markdown passes raw HTML through
                subtasks = len(exp.task.subtasks or []) or None
                rounds = [(r.index, r.status.value, budget_repo.budget_summary(session, r.id)) for r in exp.rounds]
                jobs = _page(jobs_repo.list_jobs, session, experiment_id=exp_id)
                for job in jobs:
                    for step, loss in loss_points(job.progress or {}):
                        self._losses.setdefault(job.id, {})[step] = loss
                index_of_round = {r.id: r.index for r in exp.rounds}
                job_lines = [job_line(j, index_of_round) for j in jobs]
                data = {
                    "learning_curve": learning_curve(session, exp_id),
                    "composition": segment_composition(session, exp_id),
                    "recoveries": recovery_scatter(session, exp_id),
                    "losses": {k: sorted(v.items()) for k, v in self._losses.items()
                               if k in {j.id for j in jobs}},
                }
                milestones = milestone_table(evaluation_milestones(session, exp_id))
                episodes = _page(episodes_repo.list_episodes, session, experiment_id=exp_id)
                episode_options = [f"{e.id}: round {e.round.index} {e.mode.value} {e.outcome.value if e.outcome else e.status.value}"
                                   f"{' (excluded)' if e.excluded else ''}" for e in episodes]
            lines = [f"**{title}** ({exp.protocol.value}, budget {exp.round_budget} frames/round, {exp.num_rounds} rounds)",
                     ""]
            for index, status, summary in rounds:
                frac = 0.0 if not summary.budget else min(1.0, summary.charged / summary.budget)
                bar = "█" * int(round(20 * frac)) + "░" * (20 - int(round(20 * frac)))
                lines.append(f"{round_label(index, summary.round_id)} · {status} · `{bar}` "
                             f"{summary.charged}/{summary.budget}")
            self.overview.content = "\n\n".join(lines)
            self.bars.content = "\n\n".join(job_lines) if job_lines else "no training jobs"
            if self.milestones.content != milestones:
                self.milestones.content = milestones
            renderers = {"learning_curve": partial(plot_learning_curve, subtasks=subtasks), "composition": plot_composition,
                         "recoveries": plot_scatter, "losses": plot_losses}
            for plot, value in data.items():
                key = repr(value)
                if force or self._keys.get(plot) != key:
                    png = renderers[plot](value, title)
                    self._pngs[plot] = png
                    self._keys[plot] = key
                    self.images[plot].image = png_to_rgb(png)
                    self.renders += 1
            options = episode_options or ["(none)"]
            if tuple(self.episode.options) != tuple(options):
                current = self.episode.value
                self.episode.options = options
                match = [o for o in options if o.split(":")[0] == str(current).split(":")[0]]
                self.episode.value = match[0] if match else options[0]

    def _episode_id(self) -> int | None:
        try:
            return int(str(self.episode.value).split(":", 1)[0])
        except ValueError:
            return None

    def show_episode(self) -> None:
        """Show the selected episode: its summary, segments and first recorded frame."""
        episode_id = self._episode_id()
        if episode_id is None:
            return
        with self.db.session() as session:
            try:
                ep = episodes_repo.get_episode(session, episode_id)
            except RacError:
                return
            segs = _page(segments_repo.list_segments, session, episode_id=episode_id)
            seg_text = ", ".join(f"{s.kind.value} {s.first_frame}-{s.last_frame} ({s.labeled_by.value})" for s in segs)
            info = (f"episode {ep.id}: {ep.mode.value}, {ep.outcome.value if ep.outcome else ep.status.value}, "
                    f"progress {ep.progress}{_milestone_text(ep.milestone)}, "
                    f"{ep.length} frames ({ep.human_frames} human)"
                    f"{', excluded: ' + html.escape(ep.exclude_reason or '') if ep.excluded else ''}\n\nsegments: {seg_text or '-'}")
        self.episode_info.content = info
        try:
            reader = self.store.reader(episode_id)
            n = len(reader)
        except RacError:
            n = 0
        self.frame.max = max(1, n - 1)
        self.frame.value = 0
        self.show_frame()

    def show_frame(self) -> None:
        """Show the selected frame of the selected episode, with its actor and segment."""
        episode_id = self._episode_id()
        if episode_id is None:
            return
        try:
            reader = self.store.reader(episode_id)
            i = int(self.frame.value)
            # cameras are recorded at camera rate: show the newest recorded frame at or before i
            gap = replay_gap(episode_id, len(reader), reader.cameras)
            if gap is not None:
                self.replay.image, self.replay.label = self._blank_replay, gap
                return
            for j in range(min(i, len(reader) - 1), -1, -1):
                image = reader.camera("overhead", j)
                if image is not None:
                    break
            else:
                return
            frame = reader.frame(i, decode_cameras=False)
        except RacError:
            self.replay.image, self.replay.label = self._blank_replay, replay_gap(episode_id, 0, {})
            return
        self.replay.image = image
        label = f"frame {i}: {frame.actor.value if hasattr(frame.actor, 'value') else frame.actor} / " \
                f"{frame.segment.value if hasattr(frame.segment, 'value') else frame.segment}"
        self.replay.label = label

    def _curate(self, *, exclude: bool) -> None:
        episode_id = self._episode_id()
        if episode_id is not None:
            self.curate(episode_id, exclude=exclude, reason=self.reason.value)

    def curate(self, episode_id: int, *, exclude: bool, reason: str = "") -> bool:
        """Exclude an episode from training (saying why) or include it again; False if refused."""
        reason = reason.strip()
        try:
            with self.db.session() as session:
                if exclude:
                    episodes_repo.exclude_episode(session, episode_id, reason=reason)
                else:
                    episodes_repo.include_episode(session, episode_id)
        except RacError as exc:
            self.client.add_notification("Refused", str(exc), color="red", auto_close_seconds=5.0)
            return False
        self.client.add_notification("Curated", f"episode {episode_id} {'excluded' if exclude else 'included'}",
                                     color="green", auto_close_seconds=3.0)
        self.refresh(force=False)
        self.show_episode()
        return True


WILDCARD_HOSTS = ("0.0.0.0", "::", "")  # bind-everything addresses: a browser cannot open them


def supervisor_url(settings: Any, token: str | None = None) -> str:
    """Where the full-width supervisor page is served (the API's ``/supervisor``); with ``token``
    in the ``#token=`` fragment, which the page takes to sign in and a browser never sends on."""
    host = "127.0.0.1" if settings.host in WILDCARD_HOSTS else settings.host
    host = f"[{host}]" if ":" in host else host
    url = f"http://{host}:{settings.port}/supervisor"
    return url + (f"#token={quote(token, safe='')}" if token else "")


def supervisor_link_html(settings: Any, token: str | None) -> str:
    """The console's link to the supervisor page (a new tab; the console stays signed in here)."""
    return (f'<a id="rac-supervisor-link" href="{html.escape(supervisor_url(settings, token))}" target="_blank" '
            'rel="noopener" style="display:block;padding:8px 10px;margin:4px 0 8px;border-radius:6px;'
            'background:#24292f;color:#fff;font-weight:600;text-align:center;text-decoration:none">'
            "Open the supervisor page (full width) &#8599;</a>")


def _milestone_text(index: int | None) -> str:
    """``, milestone NAME`` for an episode's furthest milestone ('' when not tracked)."""
    if index is None:
        return ""
    if index < 0:
        return ", no milestone"
    names = milestone_names()
    return f", milestone {html.escape(names[index]) if index < len(names) else index}"


JOB_ERROR_CHARS = 300  # characters of a failed job's error shown in its line (the API has all of it)


def job_line(job: Any, index_of_round: dict[int, int]) -> str:
    """A training job as the dashboard lists it: its round, status and progress, and for a failed
    job the error it failed with (markup escaped: viser's markdown passes raw HTML through)."""
    rnd = job.round_id
    where = f" · {round_label(index_of_round[rnd], rnd)}" if rnd in index_of_round else ""
    line = f"job {job.id}{where}: {job.status.value} {_job_progress(job.progress)}".rstrip()
    if job.status == JobStatus.FAILED:
        error = " ".join((job.error or "no error was recorded").split())
        if len(error) > JOB_ERROR_CHARS:
            error = error[: JOB_ERROR_CHARS - 1] + "…"
        line += f" · error: {html.escape(error)}"
    return line


def _job_progress(progress: dict[str, Any] | None) -> str:
    if not progress:
        return ""
    parts = [f"{k} {progress[k]:.4g}" if _finite(progress.get(k)) else "" for k in ("step", "loss")]
    return " · ".join(p for p in parts if p)
