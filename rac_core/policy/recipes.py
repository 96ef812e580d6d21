"""Training recipes: the optimisation settings each policy preset is meant to train with.

A preset's architecture lives in ``config`` and its recipe here, in one place, so the worker, the
learning loop, ``rac study``, the bench and the README all train a preset the same way unless a
job or an experiment says otherwise. A recipe holds ``TrainConfig`` fields; presets without one
train with the worker's defaults and then ``TrainConfig``'s.

``sim-cpu``'s recipe is what learns the simulated task on one CPU core (issue 26's probes through
the product's own loop): batch 256, lr 1e-3 with a cosine decay after a short warm-up, and a
length in epochs, not steps, so that a round's larger aggregate trains as long per sample as
round 0 did (64 passes: 40,000 steps on 100 demos of about 160,000 frames). Fewer passes left
the policy under-trained (10,000 steps, 16 epochs: sub-task 1 on 5 of 50 seeds).
"""

from __future__ import annotations

from typing import Any

from rac_core.policy.train_config import TrainConfig

TRAINING_RECIPES: dict[str, dict[str, Any]] = {
    "sim-cpu": {"batch_size": 256, "lr": 1e-3, "lr_schedule": "cosine", "warmup_steps": 300, "epochs": 64.0,
                "log_every": 100, "checkpoint_every": 5_000},
}


def training_recipe(preset: str) -> dict[str, Any]:
    """The ``TrainConfig`` fields preset ``preset`` trains with (empty: none of its own)."""
    return dict(TRAINING_RECIPES.get(preset, {}))


def _check_recipes() -> None:
    for preset, fields in TRAINING_RECIPES.items():
        TrainConfig.from_dict(fields)  # a misspelt field fails at import, naming it


_check_recipes()
