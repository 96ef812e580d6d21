"""The recorder: a station subscriber that writes frames to the frame store and files episodes in SQL.

On the loop thread it only enqueues the tick's :class:`~rac_core.frame.Frame`, which the loop
built (the frame writer encodes and fsyncs on its own thread). At the end of an episode the DB work
(segment rows, the labeller's proposals, finishing the episode and charging the round's budget)
runs on the recorder's own finisher thread, after the writer has committed every frame, so a
crash between the two leaves an episode ``recording`` that recovery turns ``incomplete`` with all
its committed frames, and never a charge without frames.

On a simulated backend (one with ``.physics``) the recorder also tracks the episode's furthest
milestone (``rac_core.sim.milestones``) on the loop thread, a few geometric tests per tick, and
files it with the episode; on other backends the episode's ``milestone`` stays NULL.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING
from itertools import groupby

import numpy as np

from rac_core.backend import Backend, Observation
from rac_core.labeller import InterventionProposal, SegmentLabeller
from rac_core.station import EpisodeSpec, EpisodeSummary, Subscriber, TickRecord
from rac_core.vocabulary import EpisodeStatus, LabeledBy, Outcome, SegmentKind
from storage.db import Database
from storage.framestore import FrameStore, FrameWriter
from storage.repositories import budget, segments

if TYPE_CHECKING:
    from rac_core.sim.milestones import MilestoneSubscriber

log = logging.getLogger(__name__)


@dataclass
class FinishedEpisode:
    """What the recorder filed for one episode."""

    episode_id: int
    summary: EpisodeSummary
    committed_frames: int
    charged: int  # frames charged to the round (0 when nothing was charged)
    segments: list[tuple[str, int, int]]  # operator segments (kind, first, last)
    proposals: list[InterventionProposal] = field(default_factory=list)  # the labeller's splits
    error: str | None = None
    milestone: int | None = None  # furthest milestone index filed (None: not tracked)


def label_runs(labels: list[str]) -> list[tuple[str, int, int]]:
    """Maximal runs of equal labels as (label, first, last), inclusive."""
    out = []
    i = 0
    for label, group in groupby(labels):
        n = len(list(group))
        out.append((label, i, i + n - 1))
        i += n
    return out


def milestone_subscriber(backend: Backend | None) -> MilestoneSubscriber | None:
    """A milestone tracker for a simulated backend (one with ``.physics``), ``None`` for others."""
    if backend is None or getattr(backend, "physics", None) is None:
        return None
    from rac_core.sim.milestones import MilestoneSubscriber  # the simulator only where there is one

    return MilestoneSubscriber.for_backend(backend)


class EpisodeRecorder(Subscriber):
    """Records the station's episodes that carry an ``episode_id``; others are ignored.

    ``backend``: the station's backend; when it is simulated, each recorded episode's furthest
    milestone is tracked and filed with it.
    """

    def __init__(
        self,
        db: Database,
        store: FrameStore,
        *,
        labeller: SegmentLabeller | None = None,
        labeller_features: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
        backend: Backend | None = None,
    ) -> None:
        self.db = db
        self.milestones = milestone_subscriber(backend)
        self.store = store
        self.labeller = labeller
        # features the labeller scores: (states, privileged) -> (T, D); default state ++ privileged
        self.labeller_features = labeller_features or (lambda s, p: np.concatenate([s, p], axis=1))
        self._writer: FrameWriter | None = None
        self._spec: EpisodeSpec | None = None
        self._labels: list[str] = []
        self._actors: list[str] = []
        self._states: list[np.ndarray] = []
        self._privileged: list[np.ndarray] = []
        self._jobs: queue.Queue = queue.Queue()
        self._finisher = threading.Thread(target=self._finish_loop, name="recorder-finisher", daemon=True)
        self._finisher.start()
        self.finished: list[FinishedEpisode] = []
        self.on_finished: list[Callable[[FinishedEpisode], None]] = []

    # -- loop thread -----------------------------------------------------------------------------
    def on_episode_start(self, spec: EpisodeSpec, first: Observation) -> None:
        self._spec = spec if spec.episode_id is not None else None
        self._labels, self._actors, self._states, self._privileged = [], [], [], []
        self._writer = self.store.open_writer(spec.episode_id) if self._spec is not None else None
        if self._writer is not None and self.milestones is not None:
            self.milestones.on_episode_start(spec, first)

    def on_step(self, record: TickRecord) -> None:
        if self._writer is None:
            return
        if self.milestones is not None:
            self.milestones.on_step(record)
        frame = record.frame
        self._writer.append(frame)  # the loop's frame as it is
        self._labels.append(frame.segment.value)
        self._actors.append(frame.actor.value)
        self._states.append(frame.state)
        self._privileged.append(record.observation.privileged)  # as observed (empty where none): stacked at the end

    def on_episode_end(self, summary: EpisodeSummary) -> None:
        if self._writer is None or self._spec is None:
            return
        milestone = None
        if self.milestones is not None:
            self.milestones.on_episode_end(summary)
            milestone = self.milestones.furthest
        job = (self._writer, summary, self._labels, self._actors, self._states, self._privileged, milestone)
        self._writer = None
        self._jobs.put(job)

    @property
    def recording_committed_frames(self) -> int:
        """Committed frames of the episode being recorded (0 between episodes); safe from any thread."""
        writer = self._writer
        return writer.committed_frames if writer is not None else 0

    # -- finisher thread -------------------------------------------------------------------------
    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until every ended episode is filed (headless runs, tests, shutdown)."""
        done = threading.Event()
        self._jobs.put(done)
        return done.wait(timeout)

    def _finish_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if isinstance(job, threading.Event):
                job.set()
                continue
            try:
                finished = self._finish(*job)
            except Exception as exc:  # the episode stays recording; recovery will mark it incomplete
                log.exception("filing episode failed")
                summary = job[1]
                finished = FinishedEpisode(summary.spec.episode_id, summary, 0, 0, [], error=str(exc))
            self.finished.append(finished)
            for callback in self.on_finished:
                callback(finished)

    def _propose(self, states: np.ndarray, privileged: np.ndarray, actors: list[str]) -> list[InterventionProposal]:
        if self.labeller is None or "human" not in actors:
            return []
        features = self.labeller_features(states, privileged)
        return self.labeller.label_episode(features, actors)

    def _finish(self, writer, summary, labels, actors, states, privileged, milestone) -> FinishedEpisode:
        committed = writer.close()
        episode_id = summary.spec.episode_id
        length = min(committed, len(labels))
        labels, actors = labels[:length], actors[:length]
        runs = label_runs(labels)
        proposals: list[InterventionProposal] = []
        if length and summary.spec.mode.value in ("rac", "hg_dagger"):
            try:
                proposals = self._propose(np.stack(states[:length]), np.stack(privileged[:length]), actors)
            except Exception:  # a labeller problem must not lose the episode
                log.exception("labeller failed on episode %s", episode_id)
        status = EpisodeStatus.ABORTED if summary.aborted else EpisodeStatus.COMPLETE
        with self.db.session() as session:
            for kind, first, last in runs:
                segments.create_segment(
                    session, episode_id, kind=SegmentKind(kind), first_frame=first, last_frame=last,
                    labeled_by=LabeledBy.OPERATOR,
                )
            for p in proposals:
                score = float(np.mean(p.distance_suffix[p.split - p.start:])) if p.end > p.split else None
                if p.split > p.start:
                    segments.create_segment(
                        session, episode_id, kind=SegmentKind.RECOVERY, first_frame=p.start,
                        last_frame=p.split - 1, labeled_by=LabeledBy.AUTO, score=None,
                    )
                if p.end > p.split:
                    segments.create_segment(
                        session, episode_id, kind=SegmentKind.CORRECTION, first_frame=p.split,
                        last_frame=p.end - 1, labeled_by=LabeledBy.AUTO, score=score,
                    )
            human = sum(1 for a in actors if a == "human")
            episode, entry = budget.finish_episode(
                session,
                episode_id,
                outcome=Outcome.FAILURE if summary.aborted else summary.outcome,
                progress=summary.progress,
                length=length,
                human_frames=human,
                intervened=summary.intervened,
                status=status,
                milestone=milestone,
                failure_reason=None if summary.outcome == Outcome.SUCCESS else summary.failure_reason,
            )
            charged = entry.frames if entry is not None else 0
        return FinishedEpisode(episode_id, summary, committed, charged, runs, proposals, milestone=milestone)
