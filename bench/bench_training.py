"""Training throughput of the ``sim-cpu`` policy against a plain ``nn.Linear`` stack of its shapes.

What the worker runs, and what it would cost without the policy's own machinery, in one process:

- **policy**: the real ``Trainer`` on the ``sim-cpu`` preset with its recipe's batch and optimiser
  (``rac_core.policy.recipes``), on samples of the simulator's shapes (39-D state, 60-D privileged
  state, 16 x 14 action chunk): the in-memory data path, normalisation, flow noise and times, the
  residual MLP with its time embedding (its layers' training products on oneDNN's float32 kernels,
  ``mlp_head.TrainingLinear``), fused AdamW;
- **plain**: a ``torch.nn.Sequential`` of ``nn.Linear`` layers with GELU between, of the same
  parameter count, regressing the flattened chunk from a pre-built input batch (no data path, no
  normalisation, no flow sampling, no layer norms): what these matmuls cost with torch's default
  BLAS path, the reference of issue 26's ratio;
- **plain, oneDNN**: the same stack built from ``TrainingLinear``: the floor for the policy's own
  kernels (the policy / plain ratio can pass 1 where oneDNN beats the BLAS, as on AMD EPYC).

Each is timed in float32 and with bfloat16 autocast (``TrainConfig.bf16``), on one torch thread
by default, after a warm-up; the figures are the steady state (the Trainer's own report over its
second half). Prints samples/s per row and policy / plain per precision, then one last line,
``samples_per_s N (...)``: the policy's figure in the recipe's precision, the quantity the worker
reports under that name (``TrainProgress.samples_per_s``, a job's ``progress.samples_per_s``) and the
one the README quotes. Check ``uptime`` first: another process on the same core makes every figure
smaller.

Usage:
    python bench/bench_training.py
    python bench/bench_training.py --steps 1200 --threads 1
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress
from rich.table import Table
from torch import nn

from rac_core.policy.config import named_config
from rac_core.policy.mlp_head import TrainingLinear
from rac_core.policy.recipes import training_recipe
from rac_core.policy.trainer import TrainConfig, Trainer

PRESET = "sim-cpu"


class SimShapedChunks:
    """Random samples of the simulator's sizes in the trainer's format (camera-free)."""

    def __init__(self, size: int, seed: int = 0):
        cfg = named_config(PRESET)
        rng = np.random.default_rng(seed)
        self.state = rng.normal(size=(size, cfg.state_dim)).astype(np.float32)
        self.privileged = rng.normal(size=(size, cfg.privileged_dim)).astype(np.float32)
        self.actions = rng.normal(size=(size, cfg.chunk, cfg.action_dim)).astype(np.float32)
        self.mask = np.ones(cfg.chunk, bool)

    def __len__(self) -> int:
        return len(self.state)

    def lowdim(self, i: int) -> dict:
        return {"state": self.state[i], "privileged": self.privileged[i], "actions": self.actions[i],
                "action_mask": self.mask}

    __getitem__ = lowdim


def policy_rate(steps: int, bf16: bool, samples: int) -> tuple[float, int, int]:
    """Steady samples/s of the real Trainer on the preset and its recipe; also params, batch."""
    recipe = {**training_recipe(PRESET), "epochs": 0.0, "steps": steps, "log_every": steps // 2,
              "checkpoint_every": 10 * steps, "device": "cpu", "bf16": bf16, "warmup_steps": 0}
    tc = TrainConfig.from_dict(recipe)
    reports = []
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(named_config(PRESET), tc, SimShapedChunks(samples), tmp, progress=reports.append)
        trainer.fit()
        params = sum(p.numel() for p in trainer.model.parameters())
    return reports[-1].samples_per_s, params, tc.batch_size


def plain_stack(params: int, linear: type[nn.Linear] = nn.Linear) -> tuple[nn.Module, int, int]:
    """``linear`` layers of the policy's width (in: its inputs, out: its chunk) with ~``params`` weights."""
    cfg = named_config(PRESET)
    inputs = cfg.state_dim + cfg.privileged_dim + cfg.chunk * cfg.action_dim + cfg.time_frequencies
    out = cfg.chunk * cfg.action_dim
    h = cfg.hidden
    edge = (inputs + 1) * h + (h + 1) * out
    depth = max(0, round((params - edge) / (h * h + h)))
    layers: list[nn.Module] = [linear(inputs, h), nn.GELU()]
    for _ in range(depth):
        layers += [linear(h, h), nn.GELU()]
    layers.append(linear(h, out))
    return nn.Sequential(*layers), inputs, out


def plain_rate(params: int, batch: int, steps: int, bf16: bool,
               linear: type[nn.Linear] = nn.Linear) -> tuple[float, int]:
    """Steady samples/s of the plain stack (second half of ``steps``); also its parameter count."""
    torch.manual_seed(0)
    net, inputs, out = plain_stack(params, linear)
    recipe = training_recipe(PRESET)
    opt = torch.optim.AdamW(net.parameters(), lr=recipe.get("lr", 1e-3), fused=True)
    x, y = torch.randn(batch, inputs), torch.randn(batch, out)
    started = None
    for step in range(steps):
        if step == steps // 2:
            started = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = (net(x).float() - y).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (steps - steps // 2) * batch / (time.perf_counter() - started), sum(p.numel() for p in net.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=800, help="optimizer steps per row (the second half is timed)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the worker trains on one)")
    ap.add_argument("--samples", type=int, default=50_000, help="training samples held in memory")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    console = Console()
    rows = []
    with Progress(console=console, transient=True) as bar:
        task = bar.add_task("timing", total=6)
        for bf16 in (False, True):
            rate, params, batch = policy_rate(args.steps, bf16, args.samples)
            bar.advance(task)
            plain, plain_params = plain_rate(params, batch, args.steps, bf16)
            bar.advance(task)
            onednn, _ = plain_rate(params, batch, args.steps, bf16, TrainingLinear)  # autocast: nn.Linear's path
            bar.advance(task)
            rows.append((bf16, rate, params, plain, plain_params, batch, onednn))
    table = Table(title=f"training {PRESET}, {args.threads} thread(s), batch {rows[0][5]}")
    for col in ("precision", "policy samples_per_s", "plain stack samples/s", "policy / plain",
                "plain, oneDNN samples/s", "policy / plain oneDNN", "params (policy, plain)"):
        table.add_column(col)
    for bf16, rate, params, plain, plain_params, _, onednn in rows:
        table.add_row("bf16 autocast" if bf16 else "float32", f"{rate:,.0f}", f"{plain:,.0f}", f"{rate / plain:.2f}",
                      f"{onednn:,.0f}", f"{rate / onednn:.2f}", f"{params:,} / {plain_params:,}")
    console.print(table)
    recipe = training_recipe(PRESET)
    chosen = next(r for r in rows if r[0] == bool(recipe.get("bf16", False)))
    # the worker's figure under the worker's name, on one line whatever the terminal's width
    console.print(f"samples_per_s {chosen[1]:,.0f} ({'bf16 autocast' if chosen[0] else 'float32'}, the recipe's "
                  f"precision; {chosen[1] / chosen[3]:.2f} of the plain stack in the same precision, "
                  f"{chosen[1] / rows[0][3]:.2f} of the float32 plain stack)", soft_wrap=True)


if __name__ == "__main__":
    main()
