"""Averaged weights: the checkpoint deploys the moving average, and a resumed run keeps it exact."""

from __future__ import annotations

import pytest
import torch
from _policy_data import Crash, SyntheticChunks, crash_at
from torch import nn

from rac_core.errors import InvalidInput
from rac_core.policy.config import named_config
from rac_core.policy.ema import WeightAverage
from rac_core.policy.trainer import TrainConfig, Trainer, load_checkpoint

CFG = named_config("tiny")


def _fit(tmp_path, name, steps, progress=None, **kw):
    tc = TrainConfig(steps=steps, batch_size=4, log_every=1, checkpoint_every=3, lr=1e-2, **kw)
    return Trainer(CFG, tc, SyntheticChunks(CFG, 10), tmp_path / name, progress=progress).fit()


def test_average_follows_the_formula_with_its_warm_up():
    net = nn.Linear(2, 1)
    avg = WeightAverage(net, decay=0.9)
    start = net.weight.detach().clone()
    with torch.no_grad():
        net.weight.add_(1.0)
    avg.update(net)  # d_1 = min(0.9, 2 / 11): mostly the new weights
    d1 = 2.0 / 11.0
    assert torch.allclose(avg.model.weight, d1 * start + (1 - d1) * net.weight)
    assert avg.rate(1000) == 0.9
    assert not any(p.requires_grad for p in avg.model.parameters())
    with pytest.raises(InvalidInput, match="ema_decay"):
        WeightAverage(net, decay=1.0)
    with pytest.raises(InvalidInput, match="ema_decay"):
        TrainConfig(ema_decay=-0.1)


def test_checkpoint_deploys_the_average_and_keeps_the_training_weights(tmp_path):
    plain = load_checkpoint(_fit(tmp_path, "plain", 6).checkpoint)
    averaged = load_checkpoint(_fit(tmp_path, "avg", 6, ema_decay=0.99).checkpoint)
    assert "train_model" not in plain and averaged["ema_updates"] == 6
    for key in plain["model"]:
        # Same seed, same steps: the training weights are the plain run's; what deploys is not.
        assert torch.equal(averaged["train_model"][key], plain["model"][key]), key
    assert any(not torch.equal(averaged["model"][k], plain["model"][k]) for k in plain["model"])


def test_resumed_run_continues_the_average_exactly(tmp_path):
    whole = load_checkpoint(_fit(tmp_path, "whole", 6, ema_decay=0.99).checkpoint)

    with pytest.raises(Crash):
        _fit(tmp_path, "crashed", 6, progress=crash_at(5), ema_decay=0.99)
    resumed = load_checkpoint(_fit(tmp_path, "crashed", 6, ema_decay=0.99).checkpoint)
    assert resumed["ema_updates"] == 6
    for key in whole["model"]:
        assert torch.equal(whole["model"][key], resumed["model"][key]), key
