"""DDP: the trainer under ``torchrun`` with two CPU processes on the gloo backend.

Run as a script (``torchrun ... test_ddp.py OUT_DIR``) this file is the worker each rank
executes; under pytest it launches that worker and checks what the ranks did.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

STEPS = 4
GLOBAL_BATCH = 6
DATASET_SIZE = 10


def _worker(out_dir: Path) -> None:
    import torch.distributed as dist
    from _policy_data import SyntheticChunks

    from rac_core.policy.config import named_config
    from rac_core.policy.trainer import TrainConfig, Trainer

    cfg = named_config("tiny")
    dataset = SyntheticChunks(cfg, DATASET_SIZE)
    reports: list[int] = []
    trainer = Trainer(
        cfg,
        TrainConfig(steps=STEPS, batch_size=GLOBAL_BATCH, log_every=1, checkpoint_every=2, seed=11),
        dataset,
        out_dir / "ckpt",
        progress=lambda p: reports.append(p.step),
    )
    result = trainer.fit()
    rank = int(os.environ["RANK"])
    record = {
        "rank": rank,
        "world": result.world,
        "reports": reports,
        "reads": dataset.reads,
        "step": result.step,
        "checksum": float(sum(p.detach().double().sum() for p in trainer.model.state_dict().values())),
        "group_left": not dist.is_initialized(),
    }
    (out_dir / f"rank{rank}.json").write_text(json.dumps(record))


@pytest.mark.slow
def test_two_gloo_processes_train_one_model(tmp_path):
    import torch

    from rac_core.policy.trainer import StepBatchSampler, load_checkpoint

    here = Path(__file__).resolve()
    root = here.parents[3]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), str(here.parent)]), OMP_NUM_THREADS="1")
    env.pop("WORLD_SIZE", None)
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    cmd = [*launcher, str(here), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, cwd=root, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]

    ranks = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert [r["world"] for r in ranks] == [2, 2]
    assert all(r["group_left"] for r in ranks)
    assert ranks[0]["checksum"] == ranks[1]["checksum"]  # the replicas stayed identical
    assert ranks[0]["reports"] == [1, 2, 3, 4] and ranks[1]["reports"] == []  # rank 0 reports alone
    assert ranks[0]["step"] == ranks[1]["step"] == STEPS

    # Each step's global batch is split between the ranks, half each, none twice.
    expected = list(StepBatchSampler(DATASET_SIZE, GLOBAL_BATCH, world=1, rank=0, seed=11, start_step=0, steps=STEPS))
    half = GLOBAL_BATCH // 2
    for step in range(STEPS):
        got = ranks[0]["reads"][step * half : (step + 1) * half] + ranks[1]["reads"][step * half : (step + 1) * half]
        assert sorted(got) == sorted(expected[step])

    payload = load_checkpoint(tmp_path / "ckpt" / "last.pt")
    assert payload["step"] == STEPS
    assert sum(float(v.double().sum()) for v in payload["model"].values()) == pytest.approx(ranks[0]["checksum"])
    fresh = torch.load(tmp_path / "ckpt" / "last.pt", weights_only=True)["optimizer"]
    assert fresh["state"][0]["step"].item() == STEPS
    assert [p.name for p in (tmp_path / "ckpt").iterdir()] == ["last.pt"]


if __name__ == "__main__":
    _worker(Path(sys.argv[1]))
