"""Policy benchmark: chunk inference latency and training throughput of the flow-matching MM-DiT.

Prints, for the ``sim-small`` and ``paper`` configurations (random weights, batch 1, the full
10-step Euler sampler through ``FlowPolicy.infer``, so normalisation and the image encoders
are included):

- chunk latency p50 / p99 in ms, and its share of the replanning budget (a chunk is requested
  at H/2 and must be ready before the current one runs out: H/2 frames at 60 Hz = 500 ms);
- the ratio to pi0's ~75 ms per chunk on an RTX 4090 (an external anchor, not measured here);
- training samples/s and the share of step time spent waiting on the data loader, from the
  real ``Trainer`` on synthetic chunks (camera images are JPEG-encoded and decoded in the
  loader, as they would be from the frame store).

Usage:
    python bench/bench_policy.py                      # CPU, 2 threads, paper inference only
    python bench/bench_policy.py --device cuda --paper-train   # on a GPU machine
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from rac_core.policy.config import PolicyConfig, named_config, parameter_breakdown
from rac_core.policy.inference import FlowPolicy
from rac_core.policy.model import FlowMMDiT
from rac_core.policy.normalize import compute_stats
from rac_core.policy.trainer import TrainConfig, Trainer

PI0_RTX4090_MS = 75.0  # openpi's reported chunk latency on an RTX 4090
REPLAN_BUDGET_MS = 500.0  # H/2 = 30 frames at 60 Hz


class BenchChunks(Dataset):
    """Random samples in the trainer's format; camera frames stored as JPEG, decoded per read."""

    def __init__(self, config: PolicyConfig, size: int, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.config = config
        self.state = rng.normal(size=(size, config.state_dim)).astype(np.float32)
        self.privileged = rng.normal(size=(size, config.privileged_dim)).astype(np.float32)
        self.actions = rng.normal(size=(size, config.chunk, config.action_dim)).astype(np.float32)
        h, w = config.image_size
        frames = [rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for _ in range(min(size, 8))]
        frames = [cv2.GaussianBlur(f, (9, 9), 3) for f in frames]  # photo-like, compresses like one
        self.jpegs = [cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for f in frames]

    def __len__(self) -> int:
        return len(self.state)

    def lowdim(self, i: int) -> dict:
        out = {"state": self.state[i], "actions": self.actions[i], "action_mask": np.ones(self.config.chunk, bool)}
        if self.config.privileged_dim:
            out["privileged"] = self.privileged[i]
        return out

    def __getitem__(self, i: int) -> dict:
        out = self.lowdim(i)
        if self.config.cameras:
            out["images"] = {
                cam: cv2.imdecode(np.frombuffer(self.jpegs[(i + k) % len(self.jpegs)], np.uint8), cv2.IMREAD_COLOR)
                for k, cam in enumerate(self.config.cameras)
            }
        return out


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def bench_inference(config: PolicyConfig, device: str, iters: int, warmup: int) -> dict:
    torch.manual_seed(0)
    data = BenchChunks(config, 64)
    normalizer = compute_stats(data.lowdim(i) for i in range(len(data)))
    policy = FlowPolicy.from_model(FlowMMDiT(config), normalizer, device=device, seed=0)
    sample = data[0]
    obs = {"state": sample["state"], "privileged": sample.get("privileged"), "images": sample.get("images", {})}
    times = []
    for i in range(warmup + iters):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        chunk = policy.infer(obs)  # returns a CPU array, so the GPU work is complete
        dt = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            times.append(dt)
    assert chunk.shape == (config.chunk, config.action_dim)
    return {
        "p50": _percentile(times, 50),
        "p99": _percentile(times, 99),
        "n": len(times),
        "mean": statistics.fmean(times),
    }


def bench_training(config: PolicyConfig, device: str, steps: int, batch: int, workers: int, bf16: bool) -> dict:
    data = BenchChunks(config, max(4 * batch, 256))
    reports = []
    tc = TrainConfig(
        steps=steps,
        batch_size=batch,
        log_every=max(1, steps // 2),
        checkpoint_every=10 * steps,
        num_workers=workers,
        device=device,
        bf16=bf16,
    )
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(config, tc, data, tmp, progress=reports.append)
        result = trainer.fit()
    steady = reports[-1]  # the second half: warm-up (first batches, allocator, workers) excluded
    return {
        "samples_per_s": steady.samples_per_s,
        "data_wait_share": steady.data_wait_share,
        "loss": result.loss,
        "steps": steps,
        "batch": batch,
        "workers": workers,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--sim-iters", type=int, default=20, help="timed sim-small chunks")
    parser.add_argument("--paper-iters", type=int, default=3, help="timed paper chunks")
    parser.add_argument("--train-steps", type=int, default=20, help="sim-small training steps")
    parser.add_argument("--train-batch", type=int, default=64, help="sim-small global batch")
    parser.add_argument("--workers", type=int, default=0, help="data-loader workers for training")
    parser.add_argument("--paper-train", action="store_true", help="also time training of the paper model")
    parser.add_argument("--paper-train-steps", type=int, default=10)
    parser.add_argument("--paper-train-batch", type=int, default=8)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast for training on CUDA")
    parser.add_argument("--skip-paper", action="store_true")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    if args.device.startswith("cuda"):
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        print(f"device: {torch.cuda.get_device_name()} (torch {torch.__version__})")
    else:
        print(f"device: CPU, {args.threads} torch threads (torch {torch.__version__})")

    configs = [("sim-small", args.sim_iters, 3)]
    if not args.skip_paper:
        configs.append(("paper", args.paper_iters, 1))
    results = {}
    for name, iters, warmup in configs:
        cfg = named_config(name)
        with torch.device("meta"):
            params = parameter_breakdown(FlowMMDiT(cfg))["total"]
        r = bench_inference(cfg, args.device, iters, warmup)
        results[name] = r
        print(
            f"[infer] {name:9s} {params / 1e6:7.1f}M params  chunk H={cfg.chunk}, {cfg.flow_steps} Euler steps: "
            f"p50 {r['p50']:8.1f} ms  p99 {r['p99']:8.1f} ms  (n={r['n']})  "
            f"= {r['p50'] / REPLAN_BUDGET_MS:.2f} x the 500 ms replanning budget, "
            f"{r['p50'] / PI0_RTX4090_MS:.2f} x pi0 on an RTX 4090"
        )
    if "paper" in results:
        print(f"[infer] paper / sim-small latency ratio: {results['paper']['p50'] / results['sim-small']['p50']:.1f}")

    trains = [("sim-small", args.train_steps, args.train_batch)]
    if args.paper_train and not args.skip_paper:
        trains.append(("paper", args.paper_train_steps, args.paper_train_batch))
    for name, steps, batch in trains:
        t = bench_training(named_config(name), args.device, steps, batch, args.workers, args.bf16)
        print(
            f"[train] {name:9s} batch {t['batch']}, {t['steps']} steps, {t['workers']} loader workers: "
            f"{t['samples_per_s']:8.1f} samples/s, {100 * t['data_wait_share']:5.1f}% of step time waiting on data "
            f"(loss {t['loss']:.3f})"
        )


if __name__ == "__main__":
    main()
