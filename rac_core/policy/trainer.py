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
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset, IterableDataset, Sampler

from rac_core.errors import Conflict, InvalidInput, NotFound
from rac_core.policy.config import PolicyConfig
from rac_core.policy.ema import WeightAverage
from rac_core.policy.flow import flow_matching_loss
from rac_core.policy.lowdim_cache import CachedRows, LowDimBatches
from rac_core.policy.model import build_model
from rac_core.policy.normalize import (
    Normalizer,
    actions_to_policy_frame,
    compute_stats_from_dataset,
    drop_state_features,
)

CHECKPOINT_FORMAT = "rac-flow-policy/1"
LR_SCHEDULES = ("constant", "cosine")
LAST_CHECKPOINT = "last.pt"


class CheckpointNotFound(NotFound):
    """No checkpoint file at the given path."""


class BadCheckpoint(InvalidInput):
    """A file that is not a checkpoint of this policy format."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one training run (the paper: AdamW, lr 1e-4 constant, batch 512)."""

    steps: int = 10_000  # optimizer steps in total; a resumed run continues up to this count
    batch_size: int = 64  # samples per optimizer step, summed over all DDP processes
    lr: float = 1e-4  # AdamW peak learning rate
    lr_schedule: str = "constant"  # "constant" (the paper) or "cosine": linear warm-up, then cosine decay to lr_min_ratio x lr at the last step
    warmup_steps: int = 0  # steps of linear warm-up from 0 to lr (both schedules)
    lr_min_ratio: float = 0.05  # final lr of the cosine schedule as a fraction of lr
    weight_decay: float = 0.01  # AdamW decoupled weight decay (torch's default)
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW moment decay rates
    grad_clip: float = 0.0  # max global gradient norm; 0 disables clipping (the paper's default AdamW)
    num_workers: int = 0  # data-loader worker processes per training process (image decoding)
    log_every: int = 10  # steps between progress reports
    checkpoint_every: int = 500  # steps between checkpoints (one is always written at the end)
    seed: int = 0  # seeds the initial weights, the sample order and the flow noise
    device: str = "auto"  # "auto" (CUDA if available), "cpu", "cuda" or "cuda:N"
    bf16: bool = False  # bfloat16 autocast on CUDA (ignored on the CPU)
    observation_noise: float = 0.0  # std of Gaussian noise added to the normalised state and privileged inputs of each training sample (targets unchanged); 0: none (the paper)
    ema_decay: float = 0.0  # > 0: the checkpoint deploys a moving average of the weights (rac_core.policy.ema); 0: the last weights (the paper)
    in_memory: bool = True  # a camera-free dataset trained by one process is read once and batched from memory

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise InvalidInput(f"{name} must be at least 1, got {getattr(self, name)}", field=name)
        if self.lr <= 0:
            raise InvalidInput(f"lr must be positive, got {self.lr}", field="lr")
        if self.lr_schedule not in LR_SCHEDULES:
            raise InvalidInput(
                f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}", field="lr_schedule"
            )
        if self.warmup_steps < 0 or not 0.0 <= self.lr_min_ratio <= 1.0:
            raise InvalidInput("warmup_steps must be >= 0 and lr_min_ratio in [0, 1]", field="warmup_steps")
        if not self.observation_noise >= 0.0:
            raise InvalidInput(f"observation_noise must be >= 0, got {self.observation_noise}", field="observation_noise")
        if not 0.0 <= self.ema_decay < 1.0:
            raise InvalidInput(f"ema_decay must be in [0, 1), got {self.ema_decay}", field="ema_decay")

    def lr_at(self, step: int) -> float:
        """Learning rate of optimizer step ``step`` (0-based): a pure function of the step, so a
        resumed run continues the same schedule."""
        if self.warmup_steps and step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        span = max(1, self.steps - self.warmup_steps - 1)
        frac = min(1.0, (step - self.warmup_steps) / span)
        return self.lr * (self.lr_min_ratio + (1.0 - self.lr_min_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["betas"] = list(self.betas)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys are refused, so a misspelt setting fails loudly."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise InvalidInput(f"unknown training config keys: {sorted(unknown)}; known: {sorted(known)}",
                               keys=sorted(unknown))
        values = dict(data)
        if "betas" in values:
            values["betas"] = tuple(values["betas"])
        return cls(**values)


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


# ---------------------------------------------------------------------------------------------
# checkpoints


def save_checkpoint(path: str | os.PathLike[str], payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` atomically: a temporary file in the same folder, fsync, then rename.

    A crash at any point leaves either the previous checkpoint or the new one, never a torn file.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(dict(payload), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:
        dir_fd = os.open(target.parent, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return target
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return target


def load_checkpoint(path: str | os.PathLike[str], map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint (tensors and plain Python only; never unpickles arbitrary objects)."""
    file = Path(path)
    if not file.is_file():
        raise CheckpointNotFound(f"checkpoint not found: {file}", path=str(file))
    try:
        payload = torch.load(file, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt or foreign files
        raise BadCheckpoint(f"cannot read checkpoint {file}: {exc}", path=str(file)) from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise BadCheckpoint(f"{file} is not a {CHECKPOINT_FORMAT} checkpoint", path=str(file))
    return payload


# ---------------------------------------------------------------------------------------------
# data


class StepBatchSampler(Sampler[list[int]]):
    """Index batches for steps ``start_step .. steps-1`` of this rank, a pure function of the seed.

    The global sample stream is the concatenation of one seeded permutation per epoch; step s
    takes global positions ``[s*B, (s+1)*B)`` and rank r keeps every ``world``-th of them.
    """

    def __init__(self, size: int, global_batch: int, *, world: int, rank: int, seed: int, start_step: int, steps: int):
        if size < 1:
            raise InvalidInput("the training dataset is empty")
        if global_batch % world:
            raise InvalidInput(
                f"batch_size {global_batch} must be divisible by the number of processes {world}"
            )
        self.size, self.global_batch = size, global_batch
        self.world, self.rank, self.seed = world, rank, seed
        self.start_step, self.steps = start_step, steps
        self._epoch = -1
        self._perm: np.ndarray | None = None

    def _permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._epoch:
            rng = np.random.default_rng([self.seed, epoch])
            self._perm, self._epoch = rng.permutation(self.size), epoch
        return self._perm

    def __iter__(self) -> Iterator[list[int]]:
        for step in range(self.start_step, self.steps):
            first = step * self.global_batch
            batch = []
            for pos in range(first + self.rank, first + self.global_batch, self.world):
                batch.append(int(self._permutation(pos // self.size)[pos % self.size]))
            yield batch

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step)


def _as_tensor(value: Any, dtype: torch.dtype | None = None) -> Tensor:
    t = value if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value))
    return t.to(dtype) if dtype is not None else t


class PolicyFrameDataset(Dataset):
    """A training dataset with its chunks' actions in the policy's ``action_frame``.

    Samples come in robot units (absolute targets); under ``action_frame="relative"`` each
    sample's actions become offsets from the tool pose of its own state
    (``normalize.actions_to_policy_frame``), so the normalisation statistics and the loss both
    see what the network predicts. ``lowdim`` is passed through when the dataset has it.
    """

    def __init__(self, dataset: Dataset, config: PolicyConfig):
        self.dataset = dataset
        self.config = config
        if hasattr(dataset, "lowdim"):
            self.lowdim = self._lowdim

    def __len__(self) -> int:
        return len(self.dataset)

    def _convert(self, sample: Mapping[str, Any]) -> dict[str, Any]:
        out = dict(sample)
        state = sample["state"]
        actions = sample["actions"]
        out["actions"] = actions_to_policy_frame(
            np.asarray(actions.numpy() if isinstance(actions, Tensor) else actions, dtype=np.float32),
            np.asarray(state.numpy() if isinstance(state, Tensor) else state, dtype=np.float32),
            self.config,
        )
        return out

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._convert(self.dataset[i])

    def _lowdim(self, i: int) -> dict[str, Any]:
        return self._convert(self.dataset.lowdim(i))


class NormalizingCollate:
    """Stacks samples into a batch and normalises state, privileged state and actions.

    Picklable, so it runs inside data-loader worker processes.
    """

    def __init__(self, normalizer: Normalizer, config: PolicyConfig):
        self.normalizer = normalizer
        self.cameras = tuple(config.cameras)
        self.privileged = config.privileged_dim > 0
        self.config = config

    def __call__(self, samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        norm = self.normalizer
        state = torch.stack([_as_tensor(s["state"], torch.float32) for s in samples])
        actions = torch.stack([_as_tensor(s["actions"], torch.float32) for s in samples])
        masks = [s.get("action_mask") for s in samples]
        mask = torch.stack(
            [
                torch.ones(actions.shape[1], dtype=torch.bool) if m is None else _as_tensor(m, torch.bool)
                for m in masks
            ]
        )
        obs: dict[str, Any] = {"state": drop_state_features(norm.normalize("state", state), self.config)}
        if self.privileged:
            priv = torch.stack([_as_tensor(s["privileged"], torch.float32) for s in samples])
            obs["privileged"] = drop_state_features(norm.normalize("privileged", priv), self.config, "privileged")
        if self.cameras:
            obs["images"] = {
                cam: torch.stack([_as_tensor(s["images"][cam], torch.uint8) for s in samples])
                for cam in self.cameras
            }
        return {"observation": obs, "actions": norm.normalize("actions", actions), "action_mask": mask}


def _to_device(batch: Any, device: torch.device) -> Any:
    if isinstance(batch, Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, Mapping):
        return {k: _to_device(v, device) for k, v in batch.items()}
    return batch


# ---------------------------------------------------------------------------------------------
# distributed context


@dataclass(frozen=True)
class _Dist:
    world: int
    rank: int
    local_rank: int
    owns_group: bool  # we initialised the process group and must destroy it

    @property
    def active(self) -> bool:
        return self.world > 1

    def barrier(self) -> None:
        if self.active:
            dist.barrier()


def _join_process_group(device_kind: str) -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(1, 0, 0, False)
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_kind == "cuda" else "gloo")
        owns = True
    return _Dist(dist.get_world_size(), dist.get_rank(), local_rank, owns)


def _resolve_device(spec: str, local_rank: int) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cuda":
        return torch.device("cuda", local_rank)
    return torch.device(spec)


def _step_generator(seed: int, step: int, rank: int) -> torch.Generator:
    return torch.Generator().manual_seed((seed * 1_000_003 + step) * 4096 + rank)


# ---------------------------------------------------------------------------------------------
# trainer


LOWDIM_KEYS = ("state", "privileged")  # observation vectors that observation_noise perturbs


def _jitter_lowdim(observation: dict[str, Any], std: float, generator: torch.Generator) -> dict[str, Any]:
    """``observation`` with Gaussian noise of ``std`` (normalised units) on its low-dimensional vectors.

    A network that must give the demonstrated chunk for any state near a demonstrated one cannot
    key on the exact values of 50 trajectories; it learns a smoother map, which is what a closed
    loop that never revisits a training state needs. Images are left alone.
    """
    out = dict(observation)
    for key in LOWDIM_KEYS:
        if key in out:
            x = out[key]
            noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=generator.device)
            out[key] = x + std * noise.to(x.device)
    return out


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
        self.train_config = train_config
        if policy_config.action_frame != "absolute":
            dataset = PolicyFrameDataset(dataset, policy_config)
        single = int(os.environ.get("WORLD_SIZE", "1")) == 1
        if train_config.in_memory and not policy_config.cameras and train_config.num_workers == 0 and single:
            # One process, no images: read every sample once, for the statistics and for batches
            # held in memory (under DDP each rank reads only its share through a DataLoader).
            dataset = CachedRows(dataset)
        self.dataset = dataset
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

    def _shared_normalizer(self, ctx: _Dist) -> Normalizer:
        if self.normalizer is not None:
            return self.normalizer
        box: list[Any] = [None]
        if ctx.rank == 0:
            box[0] = compute_stats_from_dataset(self.dataset, mode=self.policy_config.normalization).to_dict()
        if ctx.active:
            dist.broadcast_object_list(box, src=0)
        return Normalizer.from_dict(box[0])

    def _batches(self, sampler: StepBatchSampler, device: torch.device) -> Iterator[dict[str, Any]]:
        """The normalised batches of the sampler's steps: from tensors in memory for a camera-free
        policy trained by one process, else through a DataLoader (worker processes decode images)."""
        if isinstance(self.dataset, CachedRows):
            cache = LowDimBatches(self.dataset, self.normalizer, self.policy_config)
            return (cache.batch(indices) for indices in sampler)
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
        device_kind = _resolve_device(tc.device, 0).type
        ctx = _join_process_group(device_kind)
        try:
            return self._fit(ctx, started)
        finally:
            if ctx.owns_group:
                dist.destroy_process_group()

    def _fit(self, ctx: _Dist, started: float) -> TrainResult:
        tc = self.train_config
        device = _resolve_device(tc.device, ctx.local_rank)
        if device.type == "cuda":
            torch.cuda.set_device(device)

        state: dict[str, Any] | None = None
        if self.resume and self.last_checkpoint.is_file():
            state = load_checkpoint(self.last_checkpoint)
            saved = PolicyConfig.from_dict(state["policy_config"])
            if saved.replace(vision_weights=None) != self.policy_config.replace(vision_weights=None):
                raise Conflict(
                    f"checkpoint {self.last_checkpoint} was trained with a different policy config",
                    path=str(self.last_checkpoint),
                )
            self.normalizer = Normalizer.from_dict(state["normalizer"])
        else:
            self.normalizer = self._shared_normalizer(ctx)

        build_config = self.policy_config if state is None else self.policy_config.replace(vision_weights=None)
        with torch.random.fork_rng(devices=[]):  # seed the initial weights without touching the caller's RNG
            torch.manual_seed(tc.seed)
            model = build_model(build_config)
        model = model.to(device)
        optimizer = torch.optim.AdamW(
            model.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay
        )
        start_step = 0
        ema: WeightAverage | None = None
        if state is not None:
            model.load_state_dict(state.get("train_model", state["model"]))
            optimizer.load_state_dict(state["optimizer"])
            for group in optimizer.param_groups:  # a resumed run follows its own optimiser settings
                group.update(lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay)
            start_step = int(state["step"])
        if tc.ema_decay > 0:
            ema = WeightAverage(model, tc.ema_decay)
            if state is not None and "ema_updates" in state:
                ema.load_state_dict({"model": state["model"], "updates": state["ema_updates"]})
        last_loss: float | None = state.get("loss") if state else None
        if start_step >= tc.steps:
            self.model = ema.model if ema is not None else model
            return TrainResult(
                self.last_checkpoint, start_step, last_loss, start_step, time.perf_counter() - started, ctx.world
            )

        net: nn.Module = model
        if ctx.active:
            net = nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None
            )
        model.train()

        sampler = StepBatchSampler(
            len(self.dataset),
            tc.batch_size,
            world=ctx.world,
            rank=ctx.rank,
            seed=tc.seed,
            start_step=start_step,
            steps=tc.steps,
        )
        batches = self._batches(sampler, device)
        autocast = device.type == "cuda" and tc.bf16

        window_loss = torch.zeros((), device=device)
        window_steps = 0
        window_wait = 0.0
        window_start = time.perf_counter()
        step = start_step
        checkpoint = self.last_checkpoint
        while step < tc.steps:
            wait_start = time.perf_counter()
            batch = next(batches)
            window_wait += time.perf_counter() - wait_start
            batch = _to_device(batch, device)
            generator = _step_generator(tc.seed, step, ctx.rank)
            if tc.observation_noise > 0:
                batch["observation"] = _jitter_lowdim(batch["observation"], tc.observation_noise, generator)
            with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=autocast):
                loss = flow_matching_loss(
                    net,
                    batch["observation"],
                    batch["actions"],
                    batch["action_mask"],
                    generator=generator,
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            for group in optimizer.param_groups:
                group["lr"] = tc.lr_at(step)
            if tc.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
            optimizer.step()
            if ema is not None:
                ema.update(model)
            step += 1
            window_loss += loss.detach()
            window_steps += 1

            stop = self.should_stop is not None and self.should_stop()
            if ctx.active and self.should_stop is not None:
                flag = torch.tensor([1 if stop else 0], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                stop = bool(flag.item())
            final = step == tc.steps or stop
            if step % tc.log_every == 0 or final:
                mean_loss = window_loss / window_steps
                if ctx.active:
                    dist.all_reduce(mean_loss)
                    mean_loss = mean_loss / ctx.world
                last_loss = float(mean_loss.item())
                now = time.perf_counter()
                wall = max(now - window_start, 1e-9)
                if ctx.rank == 0 and self.progress is not None:
                    self.progress(
                        TrainProgress(
                            step=step,
                            steps=tc.steps,
                            loss=last_loss,
                            samples_per_s=window_steps * tc.batch_size / wall,
                            data_wait_share=min(1.0, window_wait / wall),
                            epoch=step * tc.batch_size / len(self.dataset),
                            elapsed_s=now - started,
                        )
                    )
                window_loss.zero_()
                window_steps, window_wait, window_start = 0, 0.0, time.perf_counter()
            if step % tc.checkpoint_every == 0 or final:
                if ctx.rank == 0:
                    checkpoint = save_checkpoint(self.last_checkpoint, self._payload(model, optimizer, step, last_loss, ema))
                ctx.barrier()
                if window_steps == 0:  # the checkpoint's write time is not training time
                    window_start = time.perf_counter()
            if stop:
                break
        self.model = ema.model if ema is not None else model
        return TrainResult(checkpoint, step, last_loss, start_step, time.perf_counter() - started, ctx.world)
