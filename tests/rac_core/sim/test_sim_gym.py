"""Gymnasium registration ``rac/BimanualAssembly-v0``."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import rac_core.sim  # noqa: F401 - registers the environment
from rac_core.sim.expert import ScriptedExpert


def test_environment_is_registered_and_steps() -> None:
    env = gym.make("rac/BimanualAssembly-v0")
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["state"].shape == (39,)
    assert info["progress"] == 0 and not info["failed"]
    action = env.unwrapped.backend.current_action().astype(np.float32)
    obs, reward, terminated, truncated, info = env.step(action)
    assert env.observation_space.contains(obs)
    assert reward == 0.0 and not terminated and not truncated
    assert info["position_clipped"] == (False, False)
    env.close()


def test_same_seed_same_observations_and_expert_earns_reward() -> None:
    env = gym.make("rac/BimanualAssembly-v0")
    o1, _ = env.reset(seed=4)
    o2, _ = env.reset(seed=4)
    assert o1["privileged"].tobytes() == o2["privileged"].tobytes()
    backend = env.unwrapped.backend
    expert = ScriptedExpert(backend, seed=4)
    total = 0.0
    for _ in range(900):
        _, reward, terminated, truncated, _ = env.step(expert.act(backend.observe()).astype(np.float32))
        total += reward
        if terminated or truncated or total >= 1:
            break
    assert total >= 1.0  # the first sub-task's completion is rewarded
    env.close()


def test_images_in_the_observation_space_when_cameras_are_on() -> None:
    env = gym.make("rac/BimanualAssembly-v0", cameras=("overhead",), image_size=(48, 64))
    obs, _ = env.reset(seed=0)
    assert obs["images"]["overhead"].shape == (48, 64, 3)
    assert env.observation_space.contains(obs)
    env.close()
