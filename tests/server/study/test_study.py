"""``rac study run``: the config's checks and the built-in profiles (the runs: test_study_run.py)."""

from __future__ import annotations

import json

import pytest

from rac_core.errors import InvalidInput
from server.study import PROFILES, StudyConfig

ARMS = ["batched", "hg_dagger", "rac_rule2_only", "rac", "dagger"]
CONFIG = """
name = "quick"
arms = ["batched", "hg_dagger", "rac_rule2_only", "rac", "dagger"]
demos = 2
rounds = 1
round_budget = 1500
max_round_episodes = 2
trials = 2
eval_episode_s = 5.0
collect_episode_s = 30.0
workers = 1

[training]
policy = "sim-cpu"
policy_overrides = { hidden = 64, depth = 2 }
steps = 20
batch_size = 32
lr = 1e-3
log_every = 10
checkpoint_every = 1000
device = "cpu"
"""


@pytest.mark.parametrize(("raw", "field"), [
    ({"arms": ["rac"]}, "name"),
    ({"name": "s", "arms": ["rac", "dagger2"]}, "arms"),
    ({"name": "s", "arms": []}, "arms"),
    ({"name": "s", "arms": ["rac"], "rounds": 0}, "rounds"),
    ({"name": "s", "arms": ["rac"], "round_budget": "many"}, "round_budget"),
    ({"name": "s", "arms": ["rac"], "eval_episode_s": -1}, "eval_episode_s"),
    ({"name": "s", "arms": ["rac"], "training": 3}, "training"),
    ({"name": "s", "arms": ["rac"], "budget": 5}, "budget"),
])
def test_a_bad_study_config_names_its_field(raw, field):
    with pytest.raises(InvalidInput) as err:
        StudyConfig.from_mapping(raw)
    assert err.value.context["field"] == field
    assert field in str(err.value)


def test_a_json_config_reads_like_a_toml_one(tmp_path):
    (tmp_path / "s.toml").write_text(CONFIG)
    toml = StudyConfig.load(tmp_path / "s.toml")
    (tmp_path / "s.json").write_text(json.dumps(toml.as_dict()))
    assert StudyConfig.load(tmp_path / "s.json") == toml
    assert toml.arms == tuple(ARMS) and toml.training["steps"] == 20


def test_the_profiles_are_valid_configs_of_every_arm():
    quick, paper = StudyConfig.profile("quick"), StudyConfig.profile("paper")
    assert quick.arms == paper.arms == tuple(ARMS)
    assert quick.rounds == 2 and paper.rounds >= quick.rounds  # the quick profile: 2 rounds
    assert paper.trials >= 40  # what the power calculation in server/study/config.py asks for
    assert set(PROFILES) == {"quick", "paper"}
    with pytest.raises(InvalidInput) as err:
        StudyConfig.profile("huge")
    assert "quick" in str(err.value) and err.value.context["field"] == "profile"


def test_the_batched_arm_spends_its_rounds_in_one():
    config = StudyConfig.profile("quick")
    assert config.last_round("batched") == 1 and config.last_round("rac") == config.rounds


def test_the_paper_profile_sizes_rounds_by_round_0_and_trains_by_the_recipe():
    paper = StudyConfig.profile("paper")
    assert paper.demos == 100 and paper.round_budget is None and paper.trials == 100
    assert paper.plan("rac").round_budget is None  # the loop gives each round what round 0's demos charged
    assert "steps" not in paper.training and paper.training["policy"] == "sim-cpu"  # the recipe's epochs
    assert "dagger" in paper.arms
    assert StudyConfig.from_mapping({"name": "s", "arms": ["rac"], "round_budget": None}).round_budget is None
