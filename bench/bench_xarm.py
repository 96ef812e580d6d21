"""XArmBackend benchmark: the control loop's lateness at 60 Hz on the SDK stand-in against the sim.

Runs the station loop in real time with a hold-the-pose policy for ``--seconds`` per window,
alternating the simulator (``SimBackend`` with its three cameras rendered in its render process,
as ``rac serve`` runs it) and ``XArmBackend`` on the MuJoCo stand-in for ``XArmAPI`` (its
controller thread stepping the same scene at 250 Hz, reports 4 ms old) with three camera streams
(``UVCCamera`` decoding generated MJPG clips at ``--camera-size`` and 30 fps, each in its own
capture thread), for ``--repeats`` pairs so both see the same machine load. Each window prints
ticks, late ticks (> 2 ms), dropped ticks, p50/p99/max lateness and the frames per camera the
episode saw; the last line gives the p99 ratio xarm / sim.

Usage: ``MUJOCO_GL=egl python bench/bench_xarm.py [--seconds 5] [--repeats 2] [--camera-size 640x480]``
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from rac_core.arbitration import ArbitrationMode  # noqa: E402
import cv2  # noqa: E402

from rac_core.backend import ACTION_DIM, CAMERA_NAMES  # noqa: E402
from rac_core.robot.config import parse_robot_config  # noqa: E402
from rac_core.robot.xarm import xarm_backend  # noqa: E402
from rac_core.runtime import Policy, PolicyMetadata  # noqa: E402
from rac_core.sim.env import SimBackend, SimConfig  # noqa: E402
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber  # noqa: E402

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


class NewFrames(Subscriber):
    """Counts the distinct camera frames the episode's observations carried, per camera."""

    def __init__(self) -> None:
        self.times: dict[str, set[float]] = {}

    def on_step(self, record) -> None:
        for name, t in record.observation.image_times.items():
            self.times.setdefault(name, set()).add(t)


def window(backend, seconds: float) -> dict:
    frames = NewFrames()
    loop = StationLoop(backend, policy=Hold(backend.current_action()), subscribers=[frames],
                       config=StationConfig(control_hz=60.0, max_episode_s=seconds, control_nice=None))
    t0 = time.perf_counter()
    loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=0))
    late = np.asarray(loop.stats.late_ms)
    return {"ticks": loop.stats.ticks, "late": loop.stats.late_ticks, "dropped": loop.stats.dropped_ticks,
            "p50": float(np.percentile(late, 50)), "p99": float(np.percentile(late, 99)), "max": float(late.max()),
            "wall": time.perf_counter() - t0,
            "frames": min((len(t) for t in frames.times.values()), default=0), "cameras": len(frames.times)}


def write_clips(folder: Path, width: int, height: int, seconds: float = 10.0) -> dict:
    """One MJPG clip per camera (a moving gradient, so every frame differs), as config entries."""
    cams = {}
    ramp = np.linspace(0, 255, width, dtype=np.float32)[None, :, None]
    for k, name in enumerate(CAMERA_NAMES):
        path = folder / f"{name}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (width, height))
        for i in range(int(30 * seconds)):
            img = np.broadcast_to((ramp + 8 * i + 60 * k) % 256, (height, width, 3)).astype(np.uint8)
            writer.write(np.ascontiguousarray(img))
        writer.release()
        cams[name] = {"device": str(path), "width": width, "height": height, "fps": 30}
    return cams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--camera-size", default="640x480", help="WxH of the xArm station's three camera streams")
    args = ap.parse_args()
    width, height = (int(v) for v in args.camera_size.split("x"))
    sim = SimBackend(SimConfig(cameras=CAMERA_NAMES))
    sim.connect()
    clips = tempfile.TemporaryDirectory(prefix="bench_xarm_")
    config = parse_robot_config({**CONFIG, "cameras": write_clips(Path(clips.name), width, height)})
    xarm = xarm_backend(config)
    xarm.connect()
    xarm.resume()
    p99 = {"sim": [], "xarm": []}
    print(f"sim: 3 cameras rendered {sim.config.image_size}; xarm: 3 UVC streams {width}x{height} @ 30 fps")
    try:
        for r in range(args.repeats):
            for name, backend in (("sim", sim), ("xarm", xarm)):
                w = window(backend, args.seconds)
                p99[name].append(w["p99"])
                print(f"{name:5s} #{r}  ticks {w['ticks']:5d}  late {w['late']:4d}  dropped {w['dropped']:3d}  "
                      f"lateness p50 {w['p50']:.2f} ms  p99 {w['p99']:.2f} ms  max {w['max']:.2f} ms  "
                      f"frames/camera {w['frames']} ({w['cameras']} cameras)")
    finally:
        xarm.close()
        sim.close()
        clips.cleanup()
    print(f"p99 lateness xarm/sim: {np.median(p99['xarm']) / max(np.median(p99['sim']), 1e-6):.2f}x")


if __name__ == "__main__":
    main()
