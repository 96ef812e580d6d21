"""Headless scripted collection into the DB and the frame store (``rac collect``).

One simulator, one station loop on a virtual clock (faster than real time), a scripted operator
and a policy: the same loop, arbitration, safety filter, recorder and budget accounting that a
live station uses, only with a scripted human.

Protocol ``dagger`` (simulator only) runs the policy alone in every episode of rounds k >= 1,
with the scripted expert as an oracle: ``DaggerOperator`` drives a short segment of the expert's
own trajectory in a fork of the simulator from the state the policy reached every 32 ticks, and
``OracleLabels`` in front of the recorder adds those segments to the episode as human correction
frames. The episode is intervened, so the round is charged its whole length and the oracle's
frames alone enter the dataset.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from rac_core.arbitration import ArbitrationMode
from rac_core.errors import Conflict, InvalidInput
from rac_core.operators import DEMO_NOISE, DaggerOperator, DemoOperator, HgDaggerOperator, OperatorConfig, RacOperator
from rac_core.runtime import Policy
from rac_core.station import EPISODE_LIMIT_S, EpisodeSpec, StationConfig, StationLoop
from rac_core.vocabulary import EpisodeMode, Protocol
from server.station.checkpoint_policy import checkpoint_id_of
from server.station.recorder import EpisodeRecorder, FinishedEpisode
from storage.db import Database
from storage.framestore import FrameStore
from storage.repositories import budget, experiments
from storage.repositories import episodes as episode_repo

FAILED_CORRECTION = "the scripted operator's correction timed out before the sub-task was done"


@dataclass(frozen=True)
class CollectPlan:
    """What a headless collection run does."""

    experiment_id: int
    round_index: int
    episodes: int  # upper bound; the run also stops when the round closes
    protocol: Protocol | None = None  # default: the experiment's protocol
    seed: int = 0  # episode i uses seed + i
    failure_rate: float = 0.3  # the weak baseline policy's mistakes per sub-task
    max_episode_s: float = EPISODE_LIMIT_S  # episode time limit (s)
    operator: OperatorConfig | None = None  # None: demos with DEMO_NOISE, interventions with none
    exclude_failed_corrections: bool = True  # leave out of training an episode whose correction timed out
    cameras: tuple[str, ...] = ()  # cameras to render and record (rac_core.sim.scene.CAMERAS); () = none
    image_size: tuple[int, int] = (224, 224)  # recorded image (height, width) (pixels)


@dataclass
class CollectReport:
    """Per-episode results and the round's ledger after the run."""

    episodes: list[FinishedEpisode]
    stopped_because: str
    round_id: int
    budget: int
    charged: int
    ledger_total: int
    round_status: str
    interventions: list[list[dict]] = field(default_factory=list)  # the operator's true splits per episode
    # dagger: per episode, the oracle's segments and how the policy's actions compared with them (LabelStats)
    labels: list[dict] = field(default_factory=list)


def arbitration_for(protocol: Protocol, round_index: int) -> tuple[ArbitrationMode, EpisodeMode]:
    """Station mode and DB episode mode for a protocol's round."""
    if round_index == 0 or protocol == Protocol.BATCHED_DEMOS:
        return ArbitrationMode.DEMO, EpisodeMode.DEMO
    if protocol == Protocol.HG_DAGGER:
        return ArbitrationMode.HG_DAGGER, EpisodeMode.INTERVENTION
    if protocol == Protocol.DAGGER:  # the policy drives; its episodes are filed as intervened (every frame human)
        return ArbitrationMode.DAGGER, EpisodeMode.INTERVENTION
    return ArbitrationMode.RAC, EpisodeMode.INTERVENTION


def run_collection(
    db: Database,
    store: FrameStore,
    plan: CollectPlan,
    *,
    backend=None,
    policy: Policy | None = None,
    recorder: EpisodeRecorder | None = None,
    on_episode: Callable[[FinishedEpisode], None] | None = None,
    on_episode_start: Callable[[int, int], None] | None = None,
) -> CollectReport:
    """Run scripted episodes into the plan's round until ``episodes`` ran or the round closed.

    ``on_episode_start(i, episode_id)`` is told once episode ``i`` of this run is committed as
    recording, before its first tick; ``on_episode(finished)`` once it is recorded.
    """
    from rac_core.scripted_policies import WeakExpertPolicy
    from rac_core.sim.env import SimConfig
    from server.station.sim_cameras import SteppedCameraSim, camera_every

    if plan.episodes < 1:
        raise InvalidInput(f"episodes must be >= 1, got {plan.episodes}", field="episodes")
    with db.session() as session:
        exp = experiments.get_experiment(session, plan.experiment_id)
        rnd = budget.round_by_index(session, plan.experiment_id, plan.round_index)
        protocol = plan.protocol or exp.protocol
        round_id = rnd.id
    mode, episode_mode = arbitration_for(protocol, plan.round_index)
    own_backend = backend is None
    if backend is None:  # its cameras render in step with the virtual clock, at the rate the loop records them
        sim = SimConfig(episode_seconds=plan.max_episode_s, cameras=plan.cameras, image_size=plan.image_size)
        backend = SteppedCameraSim(sim, camera_every(sim.control_hz, StationConfig.record_camera_hz))
    if not backend.is_connected:
        backend.connect()
    operator_cls = {ArbitrationMode.DEMO: DemoOperator, ArbitrationMode.RAC: RacOperator,
                    ArbitrationMode.HG_DAGGER: HgDaggerOperator, ArbitrationMode.DAGGER: DaggerOperator}[mode]
    operator = operator_cls(backend, plan.operator or OperatorConfig(
        noise=DEMO_NOISE if mode == ArbitrationMode.DEMO else 0.0))
    if policy is None and mode != ArbitrationMode.DEMO:
        policy = WeakExpertPolicy(backend, failure_rate=plan.failure_rate, seed=plan.seed)
    recorder = recorder or EpisodeRecorder(db, store, backend=backend)
    # dagger: the recorder stores the oracle's labels, not the executed actions
    recording = operator.labelling(recorder) if isinstance(operator, DaggerOperator) else recorder
    checkpoint_id = None if mode == ArbitrationMode.DEMO else checkpoint_id_of(policy)  # a demo runs no policy
    loop = StationLoop(
        backend,
        policy=policy,
        human=operator,
        config=StationConfig(control_hz=backend.control_hz, realtime=False, max_episode_s=plan.max_episode_s),
        subscribers=[recording],
    )
    finished: list[FinishedEpisode] = []
    interventions: list[list[dict]] = []
    labels: list[dict] = []
    stopped = f"ran {plan.episodes} episodes"
    try:
        for i in range(plan.episodes):
            try:
                with db.session() as session:
                    episode = budget.start_episode(
                        session, round_id, mode=episode_mode, seed=plan.seed + i,
                        initial_config={"protocol": protocol.value, "operator": "scripted",
                                        "policy": loop.policy_name},
                        policy_checkpoint_id=checkpoint_id,
                    )
                    episode_id = episode.id
            except Conflict as exc:
                stopped = f"round closed after {i} episodes ({exc})"
                break
            if on_episode_start is not None:
                on_episode_start(i, episode_id)
            loop.run_episode(EpisodeSpec(mode=mode, seed=plan.seed + i, episode_id=episode_id))
            recorder.wait_idle()
            result = recorder.finished[-1]
            finished.append(result)
            interventions.append([vars(iv).copy() for iv in operator.interventions])
            if isinstance(operator, DaggerOperator):
                labels.append(operator.stats.as_dict())
            if plan.exclude_failed_corrections and any(iv.completed is False for iv in operator.interventions):
                with db.session() as session:
                    episode_repo.exclude_episode(session, episode_id, reason=FAILED_CORRECTION)
            if on_episode is not None:
                on_episode(result)
    finally:
        loop.stop()
        if own_backend:
            backend.close()
    with db.session() as session:
        summary = budget.budget_summary(session, round_id)
        total = budget.ledger_total(session, round_id)
    return CollectReport(
        episodes=finished,
        stopped_because=stopped,
        round_id=round_id,
        budget=summary.budget,
        charged=summary.charged,
        ledger_total=total,
        round_status=summary.status.value,
        interventions=interventions,
        labels=labels,
    )
