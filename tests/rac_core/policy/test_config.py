"""The policy config's request point: the sim-cpu preset runs whole chunks, old checkpoints follow it."""

from __future__ import annotations

import pytest

from rac_core.errors import InvalidInput
from rac_core.policy.config import PolicyConfig, named_config


def test_sim_cpu_runs_its_whole_chunk_before_asking_for_the_next() -> None:
    cfg = named_config("sim-cpu")
    assert cfg.request_at == cfg.chunk == 16
    assert named_config("paper").request_at is None  # the paper's: half the chunk
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg


def test_a_checkpoint_older_than_the_field_takes_its_presets_request_point() -> None:
    old = named_config("sim-cpu").to_dict()
    del old["request_at"]
    assert PolicyConfig.from_dict(old).request_at == 16
    # another chunk length than the preset's: the preset's point may not fit, so half the chunk
    del (shorter := named_config("sim-cpu", chunk=8, request_at=None).to_dict())["request_at"]
    assert PolicyConfig.from_dict(shorter).request_at is None
    custom = named_config("tiny").to_dict() | {"name": "custom"}
    del custom["request_at"]
    assert PolicyConfig.from_dict(custom).request_at is None


def test_a_shorter_chunk_than_the_presets_request_point_runs_whole() -> None:
    assert named_config("sim-cpu", chunk=8).request_at == 8
    assert named_config("sim-cpu", chunk=32).request_at == 16
    assert named_config("sim-cpu", chunk=8, request_at=2).request_at == 2


@pytest.mark.parametrize("bad", [0, 17])
def test_a_request_point_outside_the_chunk_is_refused(bad: int) -> None:
    with pytest.raises(InvalidInput, match="request_at"):
        named_config("sim-cpu", request_at=bad)
