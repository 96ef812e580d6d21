"""Does a policy look at the part it is about to grasp? Its response to a moved part, beside the expert's.

Behaviour cloning on few demonstrations can learn "descend now" from the tool's own state: in
every demo the tool is already above the part when the descent starts, so the tool's position
predicts the action as well as the part's does. Closed loop, a tool that arrives a little off the
part then descends anyway and closes on air. This probe measures it directly.

For each seed the scripted expert runs from ``reset(seed)`` until an arm starts to descend on a
part (the right arm on the white block, the left arm on the socket's handle). At that state the
part is moved by ``--shift`` metres along x and y in turn (in the physics, so every feature of the
observation agrees), and two answers are compared with those for the unmoved part:

- the policy's chunk (sampled at noise scale 0, its mode), at its last step;
- the expert rolled forward the same number of control steps from the same state.

The response is the move of that arm's target along the shift divided by the shift: about the
same for the policy as for the expert means the policy follows the part; near 0 means it ignores
it. Prints one row per probe with the mean over seeds and both figures.

Usage:
    python bench/bench_bc_sensitivity.py W/artifacts/checkpoints/job-000001/last.pt --seeds 10
"""

from __future__ import annotations

import argparse
import copy
from dataclasses import dataclass

import numpy as np
import torch
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from rac_core.policy.inference import FlowPolicy
from rac_core.sim.env import SimBackend, SimConfig
from rac_core.sim.expert import ScriptedExpert


@dataclass(frozen=True)
class Probe:
    """One moment to probe: ``arm`` starting the step ``step`` on ``part``."""

    arm: str
    step: str
    part: str


PROBES = (Probe("right", "descend_block", "white_block"), Probe("left", "descend_handle", "blue_socket"))
ARM_SLICE = {"left": slice(0, 2), "right": slice(7, 9)}  # x, y of each arm's target in the 14-D action


def _reach(backend: SimBackend, expert: ScriptedExpert, seed: int, probe: Probe, limit: int) -> bool:
    """Run the expert from ``reset(seed)`` until ``probe.arm`` starts ``probe.step``; False if it never does."""
    obs = backend.reset(seed)
    expert.reset(seed + 1_000_003)
    for _ in range(limit):
        action = expert.act(obs)
        if expert.steps[probe.arm] == probe.step:
            return True
        backend.act(action)
        obs = backend.observe()
    return False


def _move_part(backend: SimBackend, part: str, shift: np.ndarray) -> None:
    pos, _ = backend.physics.object_pose(part)
    quat = backend.physics.object_quat(part)
    backend.physics.set_object_pose(part, pos + np.array([shift[0], shift[1], 0.0]), quat)
    backend.physics.forward()


def _expert_target(backend: SimBackend, expert: ScriptedExpert, probe: Probe, steps: int) -> np.ndarray:
    """The arm's commanded x, y after ``steps`` expert steps from here (the sim is restored after)."""
    saved, twin = backend.get_state(), copy.deepcopy(expert)
    obs = backend.observe()
    for _ in range(steps):
        action = twin.act(obs)
        backend.act(action)
        obs = backend.observe()
    backend.set_state(saved)
    backend.physics.forward()
    return action[ARM_SLICE[probe.arm]]


def _policy_target(backend: SimBackend, policy: FlowPolicy, probe: Probe) -> np.ndarray:
    policy.reset()
    chunk = np.asarray(policy.infer(backend.observe().to_dict()))
    return chunk[-1, ARM_SLICE[probe.arm]]


def respond(backend: SimBackend, expert: ScriptedExpert, policy: FlowPolicy, probe: Probe, shift: float,
            steps: int) -> tuple[float, float]:
    """Mean response (target move along the shift / shift) of the policy and of the expert."""
    saved = backend.get_state()
    base_p, base_e = _policy_target(backend, policy, probe), _expert_target(backend, expert, probe, steps)
    ratios_p, ratios_e = [], []
    for direction in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])):
        _move_part(backend, probe.part, shift * direction)
        ratios_p.append(float((_policy_target(backend, policy, probe) - base_p) @ direction) / shift)
        ratios_e.append(float((_expert_target(backend, expert, probe, steps) - base_e) @ direction) / shift)
        backend.set_state(saved)
        backend.physics.forward()
    return float(np.mean(ratios_p)), float(np.mean(ratios_e))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=10_000, help="unseen seeds start here (demos use 0..)")
    ap.add_argument("--shift", type=float, default=0.02, help="how far the part is moved (m)")
    ap.add_argument("--noise", type=float, default=1.0, help="the expert's per-episode variation")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = FlowPolicy(args.checkpoint, seed=0, noise_scale=0.0)
    backend = SimBackend(SimConfig(episode_seconds=60.0))
    backend.connect()
    expert = ScriptedExpert(backend, noise=args.noise)
    steps = policy.metadata.chunk_size
    rows = []
    with Progress(console=Console(stderr=True), transient=True) as bar:
        task = bar.add_task("probing", total=len(PROBES) * args.seeds)
        for probe in PROBES:
            found = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                if _reach(backend, expert, seed, probe, limit=60 * 20):
                    found.append(respond(backend, expert, policy, probe, args.shift, steps))
                bar.advance(task)
            rows.append((probe, found))
    backend.close()
    table = Table(title=f"response to a part moved {args.shift * 1000:.0f} mm ({steps}-step horizon)")
    for col in ("arm", "moment", "part", "seeds", "policy", "expert", "policy / expert"):
        table.add_column(col, no_wrap=True)
    for probe, found in rows:
        p = float(np.mean([f[0] for f in found])) if found else float("nan")
        e = float(np.mean([f[1] for f in found])) if found else float("nan")
        table.add_row(probe.arm, probe.step, probe.part, str(len(found)), f"{p:.2f}", f"{e:.2f}", f"{p / e:.2f}")
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
