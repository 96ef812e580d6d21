"""Every config built from a mapping refuses a key that is not one of its fields, naming it."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from rac_core.errors import InvalidInput
from rac_core.policy.config import PolicyConfig
from rac_core.policy.train_config import TrainConfig
from rac_core.strict_config import refuse_unknown_keys
from server.study import StudyConfig


@dataclass
class _Settings:
    steps: int = 1
    lr: float = 1e-3


def test_known_keys_pass_and_a_misspelt_one_is_named_with_the_known_ones():
    refuse_unknown_keys(_Settings, {"steps": 3, "lr": 0.1}, "demo config")
    with pytest.raises(InvalidInput) as caught:
        refuse_unknown_keys(_Settings, {"stpes": 3, "lr": 0.1, "zz": 0}, "demo config")
    assert caught.value.message == "unknown demo config keys: ['stpes', 'zz']; known: ['lr', 'steps']"
    assert caught.value.context == {"keys": ["stpes", "zz"], "field": "stpes"}


@pytest.mark.parametrize(("build", "what", "a_field"), [
    (lambda: TrainConfig.from_dict({"stpes": 3}), "training config", "steps"),
    (lambda: PolicyConfig.from_dict({**PolicyConfig().to_dict(), "stpes": 3}), "policy config", "cameras"),
    (lambda: StudyConfig.from_mapping({"name": "s", "arms": ["rac"], "stpes": 3}), "study config", "rounds"),
])
def test_the_training_policy_and_study_configs_share_the_rule(build, what, a_field):
    with pytest.raises(InvalidInput, match=rf"unknown {what} keys: \['stpes'\]; known: \[.*'{a_field}'"):
        build()
