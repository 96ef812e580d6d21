"""Training loop of the flow-matching policy: AdamW, atomic checkpoints, resume, DDP.

A sample of the training dataset (any map-style ``torch.utils.data.Dataset``) is

    {"state": (S,), "privileged": (P,) [optional], "images": {camera: uint8 (H, W, 3)} [optional],
     "actions": (H, 14), "action_mask": (H,) bool}

in raw units; the mask marks the real steps of a chunk (the rest is padding at an episode or
segment end and is left out of the loss). Under ``PolicyConfig.action_frame="relative"`` the
trainer wraps the dataset in ``PolicyFrameDataset``, which turns each chunk's arm targets into
offsets from the tool pose of the sample's state before statistics and loss see them. The trainer normalises in the data-loader
collate (so in worker processes when ``num_workers > 0``), draws flow noise and times from a
per-step seeded generator, and writes checkpoints holding everything needed to resume or to
serve: policy config, normalisation statistics, model and optimizer state, step.

Determinism: the sample order is a function of (seed, step) and the flow noise of
(seed, step, rank), so a run resumed from a checkpoint continues exactly like one that was
never interrupted (bit for bit on the CPU).

DDP: launched under ``torchrun`` (``WORLD_SIZE`` > 1) the trainer joins the process group
(gloo on the CPU, NCCL on GPUs), splits every global batch across ranks, and only rank 0
reports progress and writes checkpoints.

The parts live beside this module: ``train_config`` (``TrainConfig``), ``checkpoint`` (atomic
checkpoint files), ``training_data`` (sampler, action frame, collate), ``distributed`` (the
process group). Their public names are importable from here as before.
"""


from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, IterableDataset

from rac_core.errors import Conflict, InvalidInput
from rac_core.policy.checkpoint import (
    CHECKPOINT_FORMAT,
    LAST_CHECKPOINT,
    BadCheckpoint,
    CheckpointNotFound,
    load_checkpoint,
    save_checkpoint,
)
from rac_core.policy.config import PolicyConfig
from rac_core.policy.distributed import DistContext, join_process_group, resolve_device
from rac_core.policy.ema import WeightAverage
from rac_core.policy.flow import flow_matching_loss
from rac_core.policy.lowdim_cache import CachedRows, LowDimBatches
from rac_core.policy.model import build_model
from rac_core.policy.normalize import Normalizer, compute_stats_from_dataset
from rac_core.policy.train_config import LR_SCHEDULES, TrainConfig
from rac_core.policy.training_data import (
    LOWDIM_KEYS,
    NormalizingCollate,
    PolicyFrameDataset,
    StepBatchSampler,
    jitter_lowdim,
    to_device,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "LAST_CHECKPOINT",
    "LOWDIM_KEYS",
    "LR_SCHEDULES",
    "BadCheckpoint",
    "CheckpointNotFound",
    "NormalizingCollate",
    "PolicyFrameDataset",
    "StepBatchSampler",
    "TrainConfig",
    "TrainProgress",
    "TrainResult",
    "Trainer",
    "load_checkpoint",
    "save_checkpoint",
]


@dataclass(frozen=True)
class TrainProgress:
    """One progress report (rank 0 only); figures cover the steps since the previous report."""

    step: int  # optimizer steps done so far
    steps: int  # total steps of the run
    loss: float  # mean flow-matching loss over the reported steps (all ranks)
    samples_per_s: float  # training samples per second, all ranks together
    data_wait_share: float  # share of wall time spent waiting for the data loader, in [0, 1]
    epoch: float  # samples seen / dataset size
    elapsed_s: float  # wall time of this run so far, seconds


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or stopped) run produced."""

    checkpoint: Path  # the last checkpoint written
    step: int  # optimizer steps done
    loss: float | None  # last reported loss (None if no step ran in this run)
    resumed_from: int  # step of the checkpoint the run resumed from (0 for a fresh run)
    wall_s: float  # wall time of this run, seconds
    world: int = 1  # training processes (DDP ranks) that took part


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 4096 + rank)


@dataclass
class _Run:
    """The live objects of one ``fit``: process group, device, network, optimiser, average."""

    ctx: DistContext
    device: torch.device
    model: nn.Module  # the network trained (and checkpointed as ``train_model`` with an average)
    net: nn.Module  # what the loss runs: ``model``, or its DDP wrapper
    optimizer: torch.optim.Optimizer
    ema: WeightAverage | None
    start_step: int  # step of the checkpoint resumed from (0 for a fresh run)
    last_loss: float | None  # last reported loss
    started: float  # perf_counter at the start of ``fit``

    @property
    def deployed(self) -> nn.Module:
        """The weights a policy deploys: the moving average when there is one."""
        return self.ema.model if self.ema is not None else self.model


class _Window:
    """The figures of the steps since the last progress report."""

    def __init__(self, device: torch.device):
        self.loss = torch.zeros((), device=device)  # summed on the device: no sync per step
        self.steps = 0
        self.wait = 0.0  # s spent waiting for the data loader
        self.start = time.perf_counter()

    def reset(self) -> None:
        self.loss.zero_()
        self.steps, self.wait, self.start = 0, 0.0, time.perf_counter()


class Trainer:
    """Trains a ``FlowMMDiT`` (or ``FlowMLP``) on a dataset of action-chunk samples; see the module docstring.

    ``progress`` is called on rank 0 every ``log_every`` steps and at the end;
    ``should_stop`` is polled after every step: when it returns true the trainer writes a
    checkpoint and returns, and a later run resumes from it.
    """

    def __init__(
        self,
        policy_config: PolicyConfig,
        train_config: TrainConfig,
        dataset: Dataset,
        checkpoint_dir: str | os.PathLike[str],
        *,
        normalizer: Normalizer | None = None,
        progress: Callable[[TrainProgress], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
        resume: bool = True,
    ):
        if isinstance(dataset, DataLoader | IterableDataset) or not hasattr(dataset, "__getitem__"):
            # The trainer builds its own loader: the sample order must be a function of the step
            # for resume and for splitting global batches across DDP ranks.
            raise InvalidInput(
                "the trainer takes a map-style Dataset (len + indexing), not a DataLoader or iterable dataset"
            )
        self.policy_config = policy_config
        if policy_config.action_frame != "absolute":
            dataset = PolicyFrameDataset(dataset, policy_config)
        single = int(os.environ.get("WORLD_SIZE", "1")) == 1
        if train_config.in_memory and not policy_config.cameras and train_config.num_workers == 0 and single:
            # One process, no images: read every sample once, for the statistics and for batches
            # held in memory (under DDP each rank reads only its share through a DataLoader).
            dataset = CachedRows(dataset)
        self.dataset = dataset
        self.train_config = train_config.for_dataset(len(dataset))  # epochs, when given, set the steps
        self.checkpoint_dir = Path(checkpoint_dir)
        self.normalizer = normalizer
        self.progress = progress
        self.should_stop = should_stop
        self.resume = resume
        self.model: nn.Module | None = None  # the trained network (FlowMMDiT or FlowMLP) once ``fit`` returns

    @property
    def last_checkpoint(self) -> Path:
        return self.checkpoint_dir / LAST_CHECKPOINT

    def _payload(
        self, model: nn.Module, optimizer: torch.optim.Optimizer, step: int, loss: float | None,
        ema: WeightAverage | None = None,
    ) -> dict[str, Any]:
        """The checkpoint: ``model`` holds the weights a policy deploys (the average when there is
        one); with an average, ``train_model`` and ``ema_updates`` let a resumed run go on."""
        extra: dict[str, Any] = {}
        if ema is not None:
            extra = {"train_model": model.state_dict(), "ema_updates": ema.updates}
        return {
            "format": CHECKPOINT_FORMAT,
            "policy_config": self.policy_config.to_dict(),
            "train_config": self.train_config.to_dict(),
            "normalizer": self.normalizer.to_dict(),
            "model": (ema.model if ema is not None else model).state_dict(),
            **extra,
            "optimizer": optimizer.state_dict(),
            "step": step,
            "loss": loss,
            "dataset_size": len(self.dataset),
            "saved_at": time.time(),
        }

    def _shared_normalizer(self, ctx: DistContext) -> Normalizer:
        if self.normalizer is not None:
            return self.normalizer
        box: list[Any] = [None]
        if ctx.rank == 0:
            box[0] = compute_stats_from_dataset(self.dataset, mode=self.policy_config.normalization,
                                                bound=self.policy_config.normalization_bound).to_dict()
        if ctx.active:
            dist.broadcast_object_list(box, src=0)
        return Normalizer.from_dict(box[0])

    def _batches(self, sampler: StepBatchSampler, device: torch.device) -> Iterator[dict[str, Any]]:
        """The normalised batches of the sampler's steps: from tensors in memory for a camera-free
        policy trained by one process, else through a DataLoader (worker processes decode images)."""
        if isinstance(self.dataset, CachedRows):
            cache = LowDimBatches(self.dataset, self.normalizer, self.policy_config)
            return (cache.batch(sampler.indices(step)) for step in range(sampler.start_step, sampler.steps))
        loader = DataLoader(
            self.dataset,
            batch_sampler=sampler,
            collate_fn=NormalizingCollate(self.normalizer, self.policy_config),
            num_workers=self.train_config.num_workers,
            pin_memory=device.type == "cuda",
        )
        return iter(loader)

    def fit(self) -> TrainResult:
        """Run (or resume) training up to ``train_config.steps``; returns the last checkpoint."""
        tc = self.train_config
        started = time.perf_counter()
        device_kind = resolve_device(tc.device, 0).type
        ctx = join_process_group(device_kind)
        try:
            return self._fit(ctx, started)
        finally:
            if ctx.owns_group:
                dist.destroy_process_group()

    def _fit(self, ctx: DistContext, started: float) -> TrainResult:
        tc = self.train_config
        device = resolve_device(tc.device, ctx.local_rank)
        if device.type == "cuda":
            torch.cuda.set_device(device)
        state = self._resume_state(ctx)
        run = self._new_run(ctx, device, state, started)
        if run.start_step >= tc.steps:
            self.model = run.deployed
            return TrainResult(self.last_checkpoint, run.start_step, run.last_loss, run.start_step,
                               time.perf_counter() - started, ctx.world)
        if ctx.active:
            run.net = nn.parallel.DistributedDataParallel(
                run.model, device_ids=[device.index] if device.type == "cuda" else None
            )
        run.model.train()
        return self._train(run)

    def _resume_state(self, ctx: DistContext) -> dict[str, Any] | None:
        """The last checkpoint to resume from (None: a fresh run); sets the run's normalizer."""
        if not (self.resume and self.last_checkpoint.is_file()):
            self.normalizer = self._shared_normalizer(ctx)
            return None
        state = load_checkpoint(self.last_checkpoint)
        saved = PolicyConfig.from_dict(state["policy_config"])
        if saved.replace(vision_weights=None) != self.policy_config.replace(vision_weights=None):
            raise Conflict(
                f"checkpoint {self.last_checkpoint} was trained with a different policy config",
                path=str(self.last_checkpoint),
            )
        self.normalizer = Normalizer.from_dict(state["normalizer"])
        return state

    def _new_run(self, ctx: DistContext, device: torch.device, state: dict[str, Any] | None,
                 started: float) -> _Run:
        """The network (seeded, or as the checkpoint ``state`` left it), its optimiser and average."""
        tc = self.train_config
        build_config = self.policy_config if state is None else self.policy_config.replace(vision_weights=None)
        with torch.random.fork_rng(devices=[]):  # seed the initial weights without touching the caller's RNG
            torch.manual_seed(tc.seed)
            model = build_model(build_config)
        model = model.to(device)
        optimizer = torch.optim.AdamW(  # fused: one kernel for all parameters instead of one per tensor
            model.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay,
            fused=device.type in ("cpu", "cuda"),
        )
        start_step = 0
        if state is not None:
            model.load_state_dict(state.get("train_model", state["model"]))
            optimizer.load_state_dict(state["optimizer"])
            for group in optimizer.param_groups:  # a resumed run follows its own optimiser settings
                group.update(lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)
            start_step = int(state["step"])
        ema: WeightAverage | None = None
        if tc.ema_decay > 0:
            ema = WeightAverage(model, tc.ema_decay)
            if state is not None and "ema_updates" in state:
                ema.load_state_dict({"model": state["model"], "updates": state["ema_updates"]})
        last_loss: float | None = state.get("loss") if state else None
        return _Run(ctx, device, model, model, optimizer, ema, start_step, last_loss, started)

    def _train(self, run: _Run) -> TrainResult:
        """The optimizer steps from ``run.start_step``: reports, checkpoints, a requested stop."""
        tc = self.train_config
        sampler = StepBatchSampler(
            len(self.dataset),
            tc.batch_size,
            world=run.ctx.world,
            rank=run.ctx.rank,
            seed=tc.seed,
            start_step=run.start_step,
            steps=tc.steps,
        )
        batches = self._batches(sampler, run.device)
        window = _Window(run.device)
        step = run.start_step
        checkpoint = self.last_checkpoint
        while step < tc.steps:
            loss = self._step(run, batches, step, window)
            step += 1
            window.loss += loss.detach()
            window.steps += 1
            stop = self._stop_requested(run)
            final = step == tc.steps or stop
            if step % tc.log_every == 0 or final:
                self._report(run, window, step)
            if step % tc.checkpoint_every == 0 or final:
                checkpoint = self._checkpoint(run, window, step)
            if stop:
                break
        self.model = run.deployed
        return TrainResult(checkpoint, step, run.last_loss, run.start_step, time.perf_counter() - run.started,
                           run.ctx.world)

    def _step(self, run: _Run, batches: Iterator[dict[str, Any]], step: int, window: _Window) -> Tensor:
        """One optimizer step on the next batch; returns its loss."""
        tc = self.train_config
        wait_start = time.perf_counter()
        batch = next(batches)
        window.wait += time.perf_counter() - wait_start
        batch = to_device(batch, run.device)
        generator = _step_generator(tc.seed, step, run.ctx.rank)
        if tc.observation_noise > 0:
            batch["observation"] = jitter_lowdim(batch["observation"], tc.observation_noise, generator)
        autocast = run.device.type in ("cuda", "cpu") and tc.bf16
        with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=autocast):
            loss = flow_matching_loss(
                run.net,
                batch["observation"],
                batch["actions"],
                batch["action_mask"],
                generator=generator,
            )
        run.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group in run.optimizer.param_groups:
            group["lr"] = tc.lr_at(step)
        if tc.grad_clip > 0:
            nn.utils.clip_grad_norm_(run.model.parameters(), tc.grad_clip)
        run.optimizer.step()
        if run.ema is not None:
            run.ema.update(run.model)
        return loss

    def _stop_requested(self, run: _Run) -> bool:
        """``should_stop``, agreed by every rank (one rank asking stops them all)."""
        stop = self.should_stop is not None and self.should_stop()
        if run.ctx.active and self.should_stop is not None:
            flag = torch.tensor([1 if stop else 0], device=run.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop = bool(flag.item())
        return stop

    def _report(self, run: _Run, window: _Window, step: int) -> None:
        """The mean loss over ``window`` (all ranks) into ``run.last_loss``; progress on rank 0."""
        tc = self.train_config
        mean_loss = window.loss / window.steps
        if run.ctx.active:
            dist.all_reduce(mean_loss)
            mean_loss = mean_loss / run.ctx.world
        run.last_loss = float(mean_loss.item())
        now = time.perf_counter()
        wall = max(now - window.start, 1e-9)
        if run.ctx.rank == 0 and self.progress is not None:
            self.progress(
                TrainProgress(
                    step=step,
                    steps=tc.steps,
                    loss=run.last_loss,
                    samples_per_s=window.steps * tc.batch_size / wall,
                    data_wait_share=min(1.0, window.wait / wall),
                    epoch=step * tc.batch_size / len(self.dataset),
                    elapsed_s=now - run.started,
                )
            )
        window.reset()

    def _checkpoint(self, run: _Run, window: _Window, step: int) -> Path:
        """Write the checkpoint of ``step`` (rank 0; every rank waits for it); returns its path."""
        checkpoint = self.last_checkpoint
        if run.ctx.rank == 0:
            payload = self._payload(run.model, run.optimizer, step, run.last_loss, run.ema)
            checkpoint = save_checkpoint(self.last_checkpoint, payload)
        run.ctx.barrier()
        if window.steps == 0:  # the checkpoint's write time is not training time
            window.start = time.perf_counter()
        return checkpoint
