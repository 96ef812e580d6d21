"""The training loop: checkpoints (atomic, complete), crash and resume, masking, progress figures."""

from __future__ import annotations

import time

import pytest
import torch
from _policy_data import Crash, SyntheticChunks, crash_at
from torch.utils.data import DataLoader

from rac_core.errors import Conflict, InvalidInput
from rac_core.policy import trainer as trainer_module
from rac_core.policy.config import named_config
from rac_core.policy.trainer import (
    CHECKPOINT_FORMAT,
    BadCheckpoint,
    StepBatchSampler,
    TrainConfig,
    Trainer,
    load_checkpoint,
    save_checkpoint,
)


CFG = named_config("tiny")


def _train(tmp_path, name, steps, *, dataset=None, progress=None, policy_config=CFG, batch_size=4, log_every=1, **kw):
    tc = TrainConfig(steps=steps, batch_size=batch_size, log_every=log_every, **kw)
    data = dataset if dataset is not None else SyntheticChunks(policy_config, 10)
    return Trainer(policy_config, tc, data, tmp_path / name, progress=progress).fit()


def test_checkpoint_holds_config_statistics_optimizer_and_step(tmp_path):
    result = _train(tmp_path, "run", 4, checkpoint_every=100)
    assert result.step == 4 and result.resumed_from == 0 and result.loss is not None
    payload = load_checkpoint(result.checkpoint)
    assert payload["format"] == CHECKPOINT_FORMAT
    assert payload["step"] == 4
    assert payload["policy_config"] == CFG.to_dict()
    assert payload["train_config"]["steps"] == 4
    assert set(payload["normalizer"]["stats"]) == {"state", "privileged", "actions"}
    assert len(payload["optimizer"]["state"]) == len(list(payload["model"]))  # AdamW moments per tensor
    assert [p.name for p in (tmp_path / "run").iterdir()] == ["last.pt"]  # no temporary files left


def test_checkpoint_replacement_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "ckpt" / "last.pt"
    save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "step": 1})

    def torn_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(trainer_module.torch, "save", torn_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"format": CHECKPOINT_FORMAT, "step": 2})
    monkeypatch.undo()
    assert load_checkpoint(path)["step"] == 1  # the previous checkpoint is intact
    assert [p.name for p in path.parent.iterdir()] == ["last.pt"]
    (tmp_path / "foreign.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(BadCheckpoint):
        load_checkpoint(tmp_path / "foreign.pt")


def test_crash_then_resume_matches_uninterrupted_training(tmp_path):
    whole = _train(tmp_path, "whole", 6, checkpoint_every=3)

    with pytest.raises(Crash):
        _train(tmp_path, "crashed", 6, checkpoint_every=3, progress=crash_at(5))
    assert load_checkpoint(tmp_path / "crashed" / "last.pt")["step"] == 3

    reported = []
    resumed = _train(tmp_path, "crashed", 6, checkpoint_every=3, progress=lambda p: reported.append(p.step))
    assert resumed.resumed_from == 3 and resumed.step == 6
    assert reported == [4, 5, 6]  # the step count continues
    a = load_checkpoint(whole.checkpoint)["model"]
    b = load_checkpoint(resumed.checkpoint)["model"]
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert resumed.loss == pytest.approx(whole.loss, rel=1e-6)
    # Training a finished run again does nothing.
    again = _train(tmp_path, "crashed", 6)
    assert again.step == 6 and again.resumed_from == 6


def test_stop_request_checkpoints_and_a_later_run_resumes(tmp_path):
    tc = TrainConfig(steps=8, batch_size=4, log_every=100, checkpoint_every=100)
    dataset = SyntheticChunks(CFG, 10)
    done = []
    stopper = Trainer(
        CFG, tc, dataset, tmp_path / "r", progress=lambda p: done.append(p.step), should_stop=lambda: True
    )
    stopped = stopper.fit()
    assert stopped.step == 1 and done == [1]
    assert load_checkpoint(stopped.checkpoint)["step"] == 1
    assert Trainer(CFG, tc, dataset, tmp_path / "r").fit().resumed_from == 1


def test_a_data_loader_is_refused_with_the_reason(tmp_path):
    with pytest.raises(InvalidInput, match="map-style Dataset"):
        Trainer(CFG, TrainConfig(steps=1), DataLoader(SyntheticChunks(CFG, 4)), tmp_path)


def test_resume_refuses_a_checkpoint_of_another_architecture(tmp_path):
    _train(tmp_path, "run", 2)
    other = CFG.replace(depth=3)
    with pytest.raises(Conflict, match="different policy config"):
        Trainer(other, TrainConfig(steps=4, batch_size=4), SyntheticChunks(other, 10), tmp_path / "run").fit()


def test_padded_steps_stay_out_of_statistics_and_loss(tmp_path):
    padded = SyntheticChunks(CFG, 12, pad=3, pad_value=1000.0)
    result = _train(tmp_path, "pad", 3, dataset=padded)
    stats = load_checkpoint(result.checkpoint)["normalizer"]["stats"]["actions"]
    assert max(stats["max"]) < 100.0
    assert stats["count"] == int(padded.mask.sum())
    assert result.loss < 10.0  # normalised 1000s in the loss would give values around 1e5


def test_the_configured_normalisation_bound_reaches_the_checkpoint_and_the_policy(tmp_path):
    bounded = CFG.replace(normalization_bound=2.0)
    result = _train(tmp_path, "bound", 2, dataset=SyntheticChunks(bounded, 10), policy_config=bounded)
    payload = load_checkpoint(result.checkpoint)
    assert payload["normalizer"]["bound"] == 2.0 and payload["policy_config"]["normalization_bound"] == 2.0
    with pytest.raises(InvalidInput, match="normalization_bound must be positive"):
        CFG.replace(normalization_bound=-1.0)


def test_a_camera_free_dataset_is_read_once_then_batched_from_memory(tmp_path):
    class Counting(SyntheticChunks):
        def lowdim(self, i):
            self.lowdim_reads.append(i)
            return super().lowdim(i)

    data = Counting(CFG, 16)
    data.lowdim_reads = []
    reports = []
    _train(tmp_path, "memory", 6, batch_size=8, progress=reports.append, dataset=data)
    # statistics and all six batches (three epochs) from one read of each sample
    assert sorted(data.lowdim_reads) == list(range(16)) and data.reads == []
    assert [p.step for p in reports] == [1, 2, 3, 4, 5, 6]


def test_progress_reports_throughput_and_time_waiting_on_data(tmp_path):
    loads: list[tuple[float, float]] = []  # (start, end) of every sample the slow dataset loaded

    class Slow(SyntheticChunks):
        def __getitem__(self, i):
            start = time.perf_counter()
            time.sleep(0.02)
            item = super().__getitem__(i)
            loads.append((start, time.perf_counter()))
            return item

    def reporter(reports: list, times: list):
        def report(p):
            times.append(time.perf_counter())
            reports.append(p)
        return report

    fast, slow, fast_at, slow_at = [], [], [], []  # through the DataLoader, which loads the samples of each step
    _train(tmp_path, "fast", 4, batch_size=8, progress=reporter(fast, fast_at), dataset=SyntheticChunks(CFG, 16),
           in_memory=False)
    _train(tmp_path, "slow", 4, batch_size=8, progress=reporter(slow, slow_at), dataset=Slow(CFG, 16), in_memory=False)
    for reports in (fast, slow):
        assert [p.step for p in reports] == [1, 2, 3, 4]
        assert all(p.samples_per_s > 0 and 0.0 <= p.data_wait_share <= 1.0 for p in reports)
        assert all(p.loss == p.loss for p in reports)  # finite, not NaN
    assert reports[-1].epoch == pytest.approx(4 * 8 / 16)
    # Step k's window lies between the reports k-1 and k, and its samples load inside it: the share
    # is at least what the fake's loading cost of that window, whatever else the machine is doing
    # (about 160 ms of loading per ~10 ms step: ~0.9 on an idle machine).
    for k in (1, 2, 3):
        begin, end = slow_at[k - 1], slow_at[k]
        loading = sum(b - a for a, b in loads if begin < a and b < end)
        assert loading >= 8 * 0.02  # the step's eight samples
        assert slow[k].data_wait_share >= loading / (end - begin) - 1e-9, (slow[k], loading, end - begin)
        # the throughput counts the same window: the loading bounds it, the reports' spacing floors it
        assert 8 / (end - begin) <= slow[k].samples_per_s <= 8 / loading + 1e-9
        assert 8 / (fast_at[k] - fast_at[k - 1]) <= fast[k].samples_per_s
    assert sum(p.data_wait_share for p in fast) / 4 < sum(p.data_wait_share for p in slow) / 4


def test_batches_cover_every_sample_once_per_epoch_and_split_across_ranks():
    size, batch = 10, 4
    single = list(StepBatchSampler(size, batch, world=1, rank=0, seed=3, start_step=0, steps=5))
    flat = [i for b in single for i in b]
    assert sorted(flat[:10]) == list(range(10)) and sorted(flat[10:20]) == list(range(10))
    ranks = [list(StepBatchSampler(size, batch, world=2, rank=r, seed=3, start_step=0, steps=5)) for r in (0, 1)]
    for step in range(5):
        assert sorted(ranks[0][step] + ranks[1][step]) == sorted(single[step])
    tail = list(StepBatchSampler(size, batch, world=1, rank=0, seed=3, start_step=2, steps=5))
    assert tail == single[2:]


def test_a_step_batch_larger_than_the_dataset_spans_whole_epochs():
    # 25 samples a step from 10: two full epochs and half of the third, then the rest of it
    sampler = StepBatchSampler(10, 25, world=1, rank=0, seed=5, start_step=0, steps=2)
    first, second = list(sampler)
    assert sorted(first[:10]) == sorted(first[10:20]) == list(range(10))
    assert sorted(first[20:] + second[:5]) == list(range(10))
    assert [sampler.indices(k).tolist() for k in (0, 1)] == [first, second]  # the in-memory path's batches


def test_camera_policy_trains_with_loader_workers(tmp_path):
    cfg = named_config("tiny", cameras=("overhead",))
    result = _train(tmp_path, "cam", 2, policy_config=cfg, dataset=SyntheticChunks(cfg, 6), num_workers=2)
    payload = load_checkpoint(result.checkpoint)
    assert payload["policy_config"]["cameras"] == ["overhead"]
    assert any(k.startswith("encoders.overhead.trunk.") for k in payload["model"])


def test_cosine_schedule_warms_up_decays_to_its_floor_and_survives_resume(tmp_path):
    tc = TrainConfig(steps=101, lr=1e-3, lr_schedule="cosine", warmup_steps=10, lr_min_ratio=0.1)
    assert tc.lr_at(0) == pytest.approx(1e-4)  # warm-up starts low
    assert tc.lr_at(9) == pytest.approx(1e-3)
    assert tc.lr_at(10) == pytest.approx(1e-3)  # peak after warm-up
    assert tc.lr_at(100) == pytest.approx(1e-4)  # the floor at the last step
    lrs = [tc.lr_at(s) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))  # monotone decay
    assert TrainConfig(lr=3e-4).lr_at(5000) == 3e-4  # the default stays constant
    with pytest.raises(InvalidInput, match="lr_schedule"):
        TrainConfig(lr_schedule="linear")
    # A crashed cosine run resumes on the same schedule: same weights as an uninterrupted one.
    whole = _train(tmp_path, "whole", 6, checkpoint_every=3, lr=1e-2, lr_schedule="cosine", warmup_steps=2)

    def crash(p):
        if p.step == 4:
            raise RuntimeError("crash")

    with pytest.raises(RuntimeError):
        _train(tmp_path, "crashed", 6, checkpoint_every=3, progress=crash, lr=1e-2, lr_schedule="cosine",
               warmup_steps=2)
    resumed = _train(tmp_path, "crashed", 6, checkpoint_every=3, lr=1e-2, lr_schedule="cosine", warmup_steps=2)
    a, b = load_checkpoint(whole.checkpoint)["model"], load_checkpoint(resumed.checkpoint)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_run_configured_from_json_lists_resumes_from_its_checkpoint(tmp_path):
    # Job configs come from JSON, so sequence overrides arrive as lists; the checkpoint holds the
    # config it was written with, and resuming compares the two.
    listed = named_config("tiny", state_dropped=[0, 2])
    assert listed == named_config("tiny", state_dropped=(0, 2))
    _train(tmp_path, "run", 3, policy_config=listed, checkpoint_every=1)
    resumed = _train(tmp_path, "run", 5, policy_config=named_config("tiny", state_dropped=[0, 2]))
    assert resumed.resumed_from == 3 and resumed.step == 5


def test_train_config_from_dict_round_trips_and_refuses_unknown_keys():
    config = TrainConfig(steps=30, grad_clip=1.0, betas=(0.8, 0.95), bf16=True)
    assert TrainConfig.from_dict(config.to_dict()) == config
    with pytest.raises(InvalidInput, match=r"unknown training config keys: \['lr_shedule'\]"):
        TrainConfig.from_dict({"steps": 30, "lr_shedule": "cosine"})


def test_observation_noise_trains_differently_and_resumes_exactly(tmp_path):
    plain = load_checkpoint(_train(tmp_path, "plain", 6, checkpoint_every=3, lr=1e-2).checkpoint)["model"]
    noisy = _train(tmp_path, "noisy", 6, checkpoint_every=3, lr=1e-2, observation_noise=0.5)
    noisy_w = load_checkpoint(noisy.checkpoint)["model"]
    assert any(not torch.equal(plain[k], noisy_w[k]) for k in plain)

    with pytest.raises(Crash):
        _train(tmp_path, "again", 6, checkpoint_every=3, lr=1e-2, observation_noise=0.5, progress=crash_at(5))
    resumed = load_checkpoint(_train(tmp_path, "again", 6, checkpoint_every=3, lr=1e-2,
                                     observation_noise=0.5).checkpoint)["model"]
    for key in noisy_w:  # the noise is a function of the step: a resumed run draws the same
        assert torch.equal(noisy_w[key], resumed[key]), key
    with pytest.raises(InvalidInput, match="observation_noise"):
        TrainConfig(observation_noise=-1.0)


def test_epochs_size_the_run_to_its_dataset(tmp_path):
    data = SyntheticChunks(CFG, 10)
    result = _train(tmp_path, "epochs", 1, dataset=data, batch_size=4, epochs=3.0)
    assert result.step == 8  # ceil(3 passes x 10 samples / 4 per step), whatever `steps` said
    assert load_checkpoint(result.checkpoint)["train_config"]["steps"] == 8  # the schedule ran on those steps
    assert TrainConfig(steps=7, epochs=0.0).for_dataset(10_000).steps == 7  # 0: steps as given
    with pytest.raises(InvalidInput, match="epochs"):
        TrainConfig(epochs=float("nan"))


def test_bf16_autocast_trains_on_the_cpu_and_resumes_exactly(tmp_path):
    full = load_checkpoint(_train(tmp_path, "fp32", 6, lr=1e-2).checkpoint)["model"]
    half = _train(tmp_path, "bf16", 6, lr=1e-2, bf16=True, checkpoint_every=3)
    half_w = load_checkpoint(half.checkpoint)["model"]
    assert all(w.dtype == torch.float32 for w in half_w.values())  # the weights stay float32
    assert any(not torch.equal(full[k], half_w[k]) for k in full)  # bf16 matmuls: another run
    assert half.loss is not None and half.loss == half.loss  # finite, not NaN
    with pytest.raises(Crash):
        _train(tmp_path, "again", 6, lr=1e-2, bf16=True, checkpoint_every=3, progress=crash_at(5))
    again = load_checkpoint(_train(tmp_path, "again", 6, lr=1e-2, bf16=True).checkpoint)["model"]
    for key in half_w:
        assert torch.equal(half_w[key], again[key]), key
