"""An exponential moving average of a network's weights, the copy a trained policy deploys.

Diffusion and flow policies are usually deployed with averaged weights (Diffusion Policy, openpi's
``ema_decay``): the last iterate of a noisy regression moves around the minimum from step to step,
and a roll-out that chains hundreds of chunks feels every wobble of it, while the average sits
near the middle. After optimizer step ``n`` (1-based) the average moves towards the weights by

    ema <- d_n ema + (1 - d_n) w,    d_n = min(decay, (1 + n) / (10 + n)),

so early averages are not dominated by the random initial weights (the warm-up of Tarvainen and
Valpola 2017 and Diffusion Policy). Buffers (none in the policies here, but e.g. batch-norm
statistics) are copied, not averaged.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from rac_core.errors import InvalidInput


class WeightAverage:
    """The moving average of ``model``'s parameters; ``update`` it after each optimizer step."""

    def __init__(self, model: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise InvalidInput(f"ema_decay must be in (0, 1), got {decay}", field="ema_decay")
        self.decay = float(decay)
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.updates = 0

    def rate(self, n: int) -> float:
        """The decay ``d_n`` used by the ``n``-th update (1-based)."""
        return min(self.decay, (1.0 + n) / (10.0 + n))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Move the average towards ``model``'s current weights (one optimizer step's worth)."""
        self.updates += 1
        d = self.rate(self.updates)
        averaged = [p for p in self.model.parameters()]
        current = [p.detach() for p in model.parameters()]
        torch._foreach_lerp_(averaged, current, 1.0 - d)
        for mine, theirs in zip(self.model.buffers(), model.buffers()):
            mine.copy_(theirs)

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])
