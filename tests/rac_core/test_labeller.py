"""The automatic labeller against synthetic interventions whose recovery/correction split is known.

Demos follow a 3-D curve ``c(tau)`` (tau = progress 0..1) with per-demo offsets, frame noise and
time warping. A policy follows the curve to the intervention point, then (mostly) drifts off it.
A synthetic operator recovers (back to an earlier point of the curve, by an eased straight line or
by rewinding along it) and then corrects (follows the curve forward past the intervention point).
The true split is the first correction frame the operator produced.
"""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.errors import InvalidInput
from rac_core.labeller import DemoTrajectory, LabellerConfig, Rule1Violation, SegmentLabeller, feature_indices
from rac_core.vocabulary import Actor, SegmentKind

SPEED = 1.0 / 99  # progress per frame of a 100-frame demo


def curve(tau) -> np.ndarray:
    tau = np.asarray(tau, dtype=np.float64)
    return np.stack([tau, 0.4 * np.sin(np.pi * tau), 0.3 * tau**2], axis=-1)


def normal_at(tau: float) -> np.ndarray:
    tangent = curve(tau + 1e-4) - curve(tau - 1e-4)
    n = np.cross(tangent / np.linalg.norm(tangent), [0.0, 0.0, 1.0])
    return n / np.linalg.norm(n)


def make_demos(rng: np.random.Generator, n: int = 20) -> list[DemoTrajectory]:
    demos = []
    for _ in range(n):
        length = int(rng.integers(90, 111))
        warp = rng.uniform(0.9, 1.1)
        tau = np.linspace(0.0, 1.0, length) ** warp
        states = curve(tau) + rng.normal(0, 0.01, 3) + rng.normal(0, 0.002, (length, 3))
        demos.append(DemoTrajectory(states))  # progress: normalised time
    return demos


def make_intervention(rng: np.random.Generator, kind: str):
    """Return (policy frames, human frames, true split within the human frames, intervention tau)."""
    t_i = rng.uniform(0.4, 0.7)
    policy = list(curve(np.arange(0.0, t_i, SPEED)) + rng.normal(0, 0.003, (len(np.arange(0.0, t_i, SPEED)), 3)))
    t_end = min(1.0, t_i + rng.uniform(0.15, 0.25))
    if kind == "rewind":  # in distribution, but going back along the demos before going forward
        t_r = t_i - rng.uniform(0.1, 0.25)
        back, forward = curve(np.arange(t_i, t_r, -SPEED)), curve(np.arange(t_r, t_end, SPEED))
        human = np.concatenate([back, forward])
        return np.array(policy), human + rng.normal(0, 0.003, human.shape), len(back), t_i
    # the policy drifts off the demos: out of distribution
    p0, normal, drift = policy[-1], normal_at(t_i), rng.uniform(0.12, 0.2)
    policy += [p0 + normal * drift * k / 10 + [0.0, 0.0, 0.005 * k] for k in range(1, 11)]
    t_r = t_i - rng.uniform(0.1, 0.25) if kind == "recover" else t_i + 0.15  # "no_recovery": straight to the suffix
    n_rec = int(rng.integers(10, 31))
    eased = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0, 1, n_rec + 1)[1:])  # decelerating arrival
    recovery = policy[-1] + (curve(t_r) - policy[-1]) * eased[:, None]
    correction = curve(np.arange(t_r + SPEED, max(t_end, t_r + 0.1), SPEED))
    if kind == "short_correction":  # recovers, then wanders off instead of finishing the sub-task
        correction = recovery[-1] + np.outer(np.arange(1, 25) / 24, normal * -0.25 + [0, 0, 0.15])
    human = np.concatenate([recovery, correction])
    return np.array(policy), human + rng.normal(0, 0.003, human.shape), n_rec, t_i


@pytest.fixture(scope="module")
def labeller() -> SegmentLabeller:
    return SegmentLabeller(make_demos(np.random.default_rng(0)))


def propose(labeller, policy, human):
    states = np.concatenate([policy, human])
    return labeller.propose(states, len(policy), len(states)), len(policy)


@pytest.mark.parametrize("kind", ["recover", "rewind"])
def test_proposed_split_agrees_with_the_true_split(labeller, kind) -> None:
    rng = np.random.default_rng(1 if kind == "recover" else 2)
    errors, clean = [], 0
    for _ in range(40):
        policy, human, true_split, _ = make_intervention(rng, kind)
        proposal, start = propose(labeller, policy, human)
        errors.append(proposal.split - start - true_split)
        clean += not proposal.violations
    errors = np.abs(np.array(errors))
    print(
        f"\nlabeller agreement ({kind}, 40 interventions): mean |split error| {errors.mean():.2f} frames, "
        f"median {np.median(errors):.0f}, max {errors.max()}, within 4 frames {np.mean(errors <= 4):.0%}"
    )
    assert errors.mean() <= 4.0
    assert np.mean(errors <= 6) >= 0.9
    assert clean == 40  # every recover-then-correct intervention passes the rule-1 check


def test_an_intervention_that_skips_the_recovery_is_flagged(labeller) -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        proposal, _ = propose(labeller, *make_intervention(rng, "no_recovery")[:2])
        assert Rule1Violation.NO_RECOVERY in proposal.violations


def test_a_correction_that_never_reaches_the_demo_suffix_is_flagged(labeller) -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        proposal, _ = propose(labeller, *make_intervention(rng, "short_correction")[:2])
        assert Rule1Violation.CORRECTION_MISSES_SUFFIX in proposal.violations


def test_the_intervention_point_is_located_from_the_policy_frames(labeller) -> None:
    rng = np.random.default_rng(5)
    for kind in ("recover", "rewind"):
        for _ in range(10):
            policy, human, _, t_i = make_intervention(rng, kind)
            proposal, _ = propose(labeller, policy, human)
            assert proposal.intervention_progress == pytest.approx(t_i, abs=0.05)


def test_prefix_and_suffix_distances_follow_the_definition(labeller) -> None:
    early, late = curve([0.2]), curve([0.8])
    d_pre, d_suf = labeller.split_distances(np.concatenate([early, late]), tau=0.5)
    assert d_pre[0] <= labeller.threshold < d_suf[0]  # an early state is in the prefix only
    assert d_suf[1] <= labeller.threshold < d_pre[1]  # a late state is in the suffix only
    far = curve([0.5]) + [0.0, 0.0, 0.5]
    assert not labeller.in_distribution(far)[0] and labeller.in_distribution(curve([0.5]))[0]
    np.testing.assert_allclose(labeller.progress_of(curve([0.1, 0.5, 0.9])), [0.1, 0.5, 0.9], atol=0.03)


def test_label_episode_finds_every_intervention_and_labels_its_frames(labeller) -> None:
    rng = np.random.default_rng(6)
    policy, human, true_split, _ = make_intervention(rng, "recover")
    states = np.concatenate([policy, human])
    actors = [Actor.POLICY] * len(policy) + [Actor.HUMAN] * len(human)
    (proposal,) = labeller.label_episode(states, actors)
    assert (proposal.start, proposal.end) == (len(policy), len(states))
    labels = proposal.labels()
    assert len(labels) == len(human) and labels[0] == SegmentKind.RECOVERY and labels[-1] == SegmentKind.CORRECTION
    assert labels.count(SegmentKind.RECOVERY) == proposal.recovery_frames
    assert abs(proposal.recovery_frames - true_split) <= 6
    # two interventions (hg_dagger style): two proposals
    twice = labeller.label_episode(
        np.concatenate([states, states]), actors + [Actor.POLICY] * len(policy) + [Actor.HUMAN] * len(human)
    )
    n, n_pol = len(states), len(policy)
    assert [(p.start, p.end) for p in twice] == [(n_pol, n), (n + n_pol, 2 * n)]


def test_bad_inputs_are_refused(labeller) -> None:
    demos = make_demos(np.random.default_rng(7), n=3)
    with pytest.raises(InvalidInput, match="at least 2"):
        SegmentLabeller(demos[:1])
    with pytest.raises(InvalidInput, match="non-decreasing"):
        SegmentLabeller([DemoTrajectory(d.states, np.linspace(1, 0, len(d.states))) for d in demos])
    with pytest.raises(InvalidInput, match=r"shape \(N, 3\)"):
        labeller.distance(np.zeros((4, 2)))
    with pytest.raises(InvalidInput, match="start"):
        labeller.propose(np.zeros((10, 3)), 5, 5)
    with pytest.raises(InvalidInput, match="one actor per state"):
        labeller.label_episode(np.zeros((3, 3)), [Actor.HUMAN])
    assert LabellerConfig().k == 5


def test_feature_selection_keeps_positions_and_openings_only() -> None:
    names = ["left.ee_pos.x", "left.ee_linvel.x", "left.gripper_opening", "left.gripper_opening_vel",
             "left.gripper_force", "white_block.pos.z", "white_block.quat.w", "platform.pos.x"]
    assert [names[i] for i in feature_indices(names)] == ["left.ee_pos.x", "left.gripper_opening", "white_block.pos.z"]
    with pytest.raises(InvalidInput, match="no feature"):
        feature_indices(["a", "b"])
