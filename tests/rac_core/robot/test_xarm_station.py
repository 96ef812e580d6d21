"""A station episode through XArmBackend on the stand-in: the policy moves the arms; a fault stops it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from rac_core.arbitration import ArbitrationMode
from rac_core.backend import ACTION_DIM, ARMS
from rac_core.robot.config import parse_robot_config
from rac_core.robot.stand_in import stand_in_factory
from rac_core.robot.xarm import XArmBackend
from rac_core.runtime import Policy, PolicyMetadata
from rac_core.sim.env import STATE_NAMES
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber
from tests.rac_core.robot.test_xarm_backend import CONFIG, wait_until

POSE = [STATE_NAMES.index(f"{arm}.{part}.{a}") for arm in ARMS for part in ("ee_pos", "ee_rotvec") for a in "xyz"]


class ReachForward(Policy):
    """Holds the tools' starting pose with the left tool 6 cm further forward (+x)."""

    def __init__(self) -> None:
        self.goal: np.ndarray | None = None

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="reach-forward", chunk_size=10)

    def reset(self) -> None:
        self.goal = None

    def infer(self, observation) -> np.ndarray:
        if self.goal is None:
            pose = np.asarray(observation["state"], float)[POSE].reshape(2, 6)
            self.goal = np.concatenate([pose[0], [0.0], pose[1], [0.0]])
            self.goal[0] += 0.06
        return np.tile(self.goal, (10, 1)).reshape(10, ACTION_DIM)


class Collect(Subscriber):
    def __init__(self):
        self.records, self.summary = [], None

    def on_step(self, record):
        self.records.append(record)

    def on_episode_end(self, summary):
        self.summary = summary


@pytest.fixture
def station():
    config = parse_robot_config(CONFIG)
    rig, factory = stand_in_factory({arm: config.arm(arm).ip for arm in ARMS}, noise=0.0)
    backend = XArmBackend(config, api_factory=factory)
    backend.connect()
    backend.resume()
    sub = Collect()
    loop = StationLoop(backend, policy=ReachForward(), subscribers=[sub],
                       config=StationConfig(control_hz=backend.control_hz, max_episode_s=2.0, control_nice=None))
    loop.start()
    yield backend, loop, sub
    loop.stop()
    backend.close()
    rig.close()


def left_x(backend: XArmBackend) -> float:
    return float(backend.observe().state[STATE_NAMES.index("left.ee_pos.x")])


def test_an_eval_episode_moves_the_real_arms_where_the_policy_says(station):
    backend, loop, sub = station
    start = left_x(backend)
    loop.start_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=0))
    assert wait_until(lambda: sub.summary is not None, timeout=15.0)
    assert sub.summary.length > 60  # it ran in real time at 60 Hz for up to 2 s
    assert left_x(backend) > start + 0.04
    assert loop.snapshot().last_error is None


def test_a_controller_error_mid_episode_stops_it_and_is_shown(station):
    backend, loop, sub = station
    loop.start_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=0))
    assert wait_until(lambda: len(sub.records) > 10, timeout=10.0)
    backend.apis["left"].inject_error(31)
    assert wait_until(lambda: sub.summary is not None, timeout=5.0)
    # the episode ends as a failure at the next tick, filed with the SDK's message, and the
    # snapshot shows the hold (the SDK's own wording when installed, the backend's table otherwise)
    assert "left arm: error 31: collision caused abnormal current" in sub.summary.failure_reason.lower()
    assert loop.snapshot().last_error is None and "error 31" in loop.snapshot().held
    assert backend.held
    frames = len(sub.records)
    time.sleep(0.2)  # a stopped episode must record nothing more; nothing to wait for
    assert len(sub.records) == frames
