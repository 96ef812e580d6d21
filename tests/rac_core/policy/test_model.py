"""The MM-DiT network: shapes, per-stream weights, joint attention, adaLN time, encoders, size."""

from __future__ import annotations

import pytest
import torch
from torchvision.models import resnet18

from rac_core.errors import InvalidInput
from rac_core.policy.config import (
    PRESET_NAMES,
    PolicyConfig,
    UnknownPolicyConfig,
    format_parameter_breakdown,
    named_config,
    parameter_breakdown,
)
from rac_core.policy.model import BadObservation, FlowMMDiT, MissingVisionWeights

PAPER_PARAMETERS = 367.865e6  # Appendix A of the paper


def _camera_tiny(**overrides) -> PolicyConfig:
    return named_config("tiny", cameras=("overhead", "left_wrist"), **overrides)


def _batch(cfg: PolicyConfig, b: int = 3, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {"state": torch.randn(b, cfg.state_dim, generator=g)}
    if cfg.privileged_dim:
        obs["privileged"] = torch.randn(b, cfg.privileged_dim, generator=g)
    obs["images"] = {
        cam: torch.randint(0, 256, (b, 40, 48, 3), generator=g, dtype=torch.uint8) for cam in cfg.cameras
    }
    return obs


def _randomise_modulation(model: FlowMMDiT) -> None:
    """adaLN-Zero makes a fresh model output zero; give the gates values to see information flow."""
    g = torch.Generator().manual_seed(1)
    for name, p in model.named_parameters():
        if "modulation" in name or name.startswith("final.out"):
            with torch.no_grad():
                p.copy_(0.2 * torch.randn(p.shape, generator=g))


def test_velocity_has_one_output_per_action_token_and_fresh_model_outputs_zero():
    cfg = _camera_tiny()
    model = FlowMMDiT(cfg)
    obs = _batch(cfg)
    tokens = model.encode_observation(obs)
    assert tokens.shape == (3, 2 + 1 + 1, cfg.hidden)  # two cameras, proprio, privileged
    x = torch.randn(3, cfg.chunk, cfg.action_dim)
    v = model(obs, x, torch.rand(3))
    assert v.shape == (3, cfg.chunk, cfg.action_dim)
    assert torch.count_nonzero(v) == 0  # adaLN-Zero head: training starts from the zero field


def test_each_block_has_separate_stream_weights_and_the_last_observation_stream_is_key_value_only():
    model = FlowMMDiT(named_config("tiny", depth=3))
    for i, block in enumerate(model.blocks):
        obs_params = {id(p) for p in block.obs.parameters()}
        act_params = {id(p) for p in block.act.parameters()}
        assert obs_params.isdisjoint(act_params)
        assert hasattr(block.act, "mlp")
        assert hasattr(block.obs, "mlp") == (i < 2)


def test_observation_reaches_action_tokens_through_joint_attention_and_time_through_adaln():
    cfg = _camera_tiny()
    model = FlowMMDiT(cfg).eval()
    _randomise_modulation(model)
    obs = _batch(cfg, b=2)
    x = torch.randn(2, cfg.chunk, cfg.action_dim)
    tau = torch.tensor([0.3, 0.3])
    base = model(obs, x, tau)
    for change in ("state", "privileged"):
        other = dict(obs)
        other[change] = obs[change] + 1.0
        assert not torch.allclose(model(other, x, tau), base, atol=1e-5), change
    other_img = dict(obs, images=dict(obs["images"], left_wrist=255 - obs["images"]["left_wrist"]))
    assert not torch.allclose(model(other_img, x, tau), base, atol=1e-5)
    assert not torch.allclose(model(obs, x, torch.tensor([0.9, 0.9])), base, atol=1e-5)
    # Samples in a batch do not see each other.
    first = {"state": obs["state"][:1], "privileged": obs["privileged"][:1]}
    first["images"] = {cam: img[:1] for cam, img in obs["images"].items()}
    single = model(first, x[:1], tau[:1])
    torch.testing.assert_close(single, base[:1], atol=1e-5, rtol=1e-4)


def test_bad_observations_are_refused_with_the_reason():
    cfg = _camera_tiny()
    model = FlowMMDiT(cfg)
    obs = _batch(cfg)
    x = torch.randn(3, cfg.chunk, cfg.action_dim)
    with pytest.raises(BadObservation, match="left_wrist"):
        model({**obs, "images": {"overhead": obs["images"]["overhead"]}}, x, torch.rand(3))
    with pytest.raises(BadObservation, match="uint8"):
        bad = dict(obs["images"], overhead=obs["images"]["overhead"].float())
        model({**obs, "images": bad}, x, torch.rand(3))
    with pytest.raises(BadObservation, match="state"):
        model({**obs, "state": torch.randn(3, cfg.state_dim + 1)}, x, torch.rand(3))
    with pytest.raises(BadObservation, match="noised chunk"):
        model(obs, torch.randn(3, cfg.chunk + 1, cfg.action_dim), torch.rand(3))


def test_vision_weights_come_from_a_local_file_only(tmp_path):
    reference = resnet18(weights=None)  # stands in for an ImageNet file copied to the machine
    path = tmp_path / "resnet18.pth"
    torch.save(reference.state_dict(), path)
    model = FlowMMDiT(named_config("tiny", cameras=("overhead",), vision_weights=str(path)))
    trunk = model.encoders["overhead"].trunk.state_dict()
    for key, value in reference.state_dict().items():
        if not key.startswith("fc."):
            assert torch.equal(trunk[key], value), key
    fresh = FlowMMDiT(named_config("tiny", cameras=("overhead",))).encoders["overhead"].trunk
    assert not torch.equal(fresh.conv1.weight, reference.conv1.weight)
    with pytest.raises(MissingVisionWeights):
        FlowMMDiT(named_config("tiny", cameras=("overhead",), vision_weights=str(tmp_path / "absent.pth")))


def test_paper_configuration_lands_within_ten_percent_of_the_papers_parameter_count():
    cfg = named_config("paper")
    assert (cfg.hidden, cfg.depth, cfg.heads, cfg.chunk) == (768, 12, 12, 60)
    assert (cfg.state_dim, cfg.action_dim, cfg.vision_backbone, len(cfg.cameras)) == (40, 14, "resnet50", 3)
    with torch.device("meta"):  # no memory for 380M weights
        model = FlowMMDiT(cfg)
    counts = parameter_breakdown(model)
    print(f"\npaper configuration, parameters per part:\n{format_parameter_breakdown(counts)}")
    print(f"ratio to the paper's 367.865M: {counts['total'] / PAPER_PARAMETERS:.3f}")
    assert abs(counts["total"] - PAPER_PARAMETERS) / PAPER_PARAMETERS < 0.10
    assert counts["vision encoders (ResNet trunks)"] == 3 * 23_508_032  # torchvision ResNet-50 minus fc
    transformer = counts["MM-DiT observation stream"] + counts["MM-DiT action stream"]
    assert 280e6 < transformer < 320e6  # the paper's "300 million parameter MM-DiT"
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


def test_presets_and_config_validation():
    assert set(PRESET_NAMES) == {"paper", "sim-small", "sim-cpu", "tiny"}
    from rac_core.sim import PRIVILEGED_NAMES, STATE_NAMES

    small = named_config("sim-small")
    assert small.cameras == ()
    assert (small.state_dim, small.privileged_dim) == (len(STATE_NAMES), len(PRIVILEGED_NAMES))
    with torch.device("meta"):
        assert parameter_breakdown(FlowMMDiT(small))["total"] < 2e6
    assert named_config("sim-small", state_dim=12).state_dim == 12
    cfg = _camera_tiny()
    assert PolicyConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(UnknownPolicyConfig):
        named_config("huge")
    with pytest.raises(InvalidInput, match="divisible"):
        named_config("tiny", hidden=30, heads=4)
    with pytest.raises(InvalidInput, match="vision_backbone"):
        named_config("tiny", vision_backbone="vit")
    with pytest.raises(InvalidInput, match="unknown policy config keys"):
        PolicyConfig.from_dict({**cfg.to_dict(), "bogus": 1})


def test_every_parameter_takes_part_in_the_loss():
    """DDP needs this: a parameter that never receives a gradient stalls the all-reduce."""
    from rac_core.policy.flow import flow_matching_loss

    cfg = _camera_tiny(depth=2)
    model = FlowMMDiT(cfg)
    obs = _batch(cfg)
    flow_matching_loss(model, obs, torch.randn(3, cfg.chunk, cfg.action_dim)).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None]
    assert missing == []
