"""XArmBackend benchmark: the control loop's lateness at 60 Hz on the SDK stand-in against the sim.

Runs the station loop in real time with a hold-the-pose policy for ``--seconds`` per window,
alternating the simulator (``SimBackend``, no cameras) and ``XArmBackend`` on the MuJoCo stand-in
for ``XArmAPI`` (its controller thread stepping the same scene at 250 Hz, reports 4 ms old), for
``--repeats`` pairs so both see the same machine load. Each window prints ticks, late ticks
(> 2 ms), dropped ticks and p50/p99/max lateness; the last line gives the p99 ratio xarm / sim.
Cameras are not included yet: XArmBackend has no camera streams wired in.

Usage: ``MUJOCO_GL=egl python bench/bench_xarm.py [--seconds 5] [--repeats 2]``
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from rac_core.arbitration import ArbitrationMode  # noqa: E402
from rac_core.backend import ACTION_DIM, ARMS  # noqa: E402
from rac_core.robot.config import parse_robot_config  # noqa: E402
from rac_core.robot.stand_in import stand_in_factory  # noqa: E402
from rac_core.robot.xarm import XArmBackend  # noqa: E402
from rac_core.runtime import Policy, PolicyMetadata  # noqa: E402
from rac_core.sim.env import SimBackend, SimConfig  # noqa: E402
from rac_core.station import EpisodeSpec, StationConfig, StationLoop  # noqa: E402

CONFIG = {"arms": {"left": {"ip": "10.0.0.1", "base_position": [0.0, 0.40, 0.0]},
                   "right": {"ip": "10.0.0.2", "base_position": [0.0, -0.40, 0.0]}}, "stand_in": True}


class Hold(Policy):
    """Holds the pose the episode started from (the loop's cost, not the policy's)."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = np.asarray(action, float)

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="hold", chunk_size=10)

    def infer(self, observation) -> np.ndarray:
        return np.tile(self.action, (10, 1)).reshape(10, ACTION_DIM)


def window(backend, seconds: float) -> dict:
    loop = StationLoop(backend, policy=Hold(backend.current_action()),
                       config=StationConfig(control_hz=60.0, max_episode_s=seconds, control_nice=None))
    t0 = time.perf_counter()
    loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=0))
    late = np.asarray(loop.stats.late_ms)
    return {"ticks": loop.stats.ticks, "late": loop.stats.late_ticks, "dropped": loop.stats.dropped_ticks,
            "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
            "wall": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    sim = SimBackend(SimConfig())
    sim.connect()
    config = parse_robot_config(CONFIG)
    rig, factory = stand_in_factory({arm: config.arm(arm).ip for arm in ARMS})
    xarm = XArmBackend(config, api_factory=factory)
    xarm.connect()
    xarm.resume()
    p99 = {"sim": [], "xarm": []}
    try:
        for r in range(args.repeats):
            for name, backend in (("sim", sim), ("xarm", xarm)):
                w = window(backend, args.seconds)
                p99[name].append(w["p99"])
                print(f"{name:5s} #{r}  ticks {w['ticks']:5d}  late {w['late']:4d}  dropped {w['dropped']:3d}  "
                      f"lateness p50 {w['p50']:.2f} ms  p99 {w['p99']:.2f} ms  max {w['max']:.2f} ms")
    finally:
        xarm.close()
        rig.close()
        sim.close()
    print(f"p99 lateness xarm/sim: {np.median(p99['xarm']) / max(np.median(p99['sim']), 1e-6):.2f}x")


if __name__ == "__main__":
    main()
