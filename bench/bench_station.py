"""Station benchmark: real-time loop lateness with cameras and recording, per-tick cost, headless speed, teleop latency.

Prints:
1. loop lateness p50/p99 and the share of late ticks at 60 Hz, with three 224x224 cameras rendered
   in their process, recorded at 15 Hz through the frame store, and the chunk runner inferring;
2. the station's per-tick cost (headless, virtual clock) as a ratio to the bare control step
   (``backend.act``: IK + physics substeps) on the same backend;
3. headless scripted episodes per minute (RaC operator + weak policy);
4. teleop message -> applied action latency (websocket device -> clutch -> backend.act), p50/p99.

Usage: python bench/bench_station.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

from rac_core.arbitration import ArbitrationMode, Event  # noqa: E402
from rac_core.backend import CAMERA_NAMES  # noqa: E402
from rac_core.operators import OperatorConfig, RacOperator  # noqa: E402
from rac_core.scripted_policies import WeakExpertPolicy  # noqa: E402
from rac_core.sim.env import SimBackend, SimConfig  # noqa: E402
from rac_core.station import EpisodeSpec, StationConfig, StationLoop, Subscriber, TeleopInput  # noqa: E402
from rac_core.teleop import WebXRTeleopDevice  # noqa: E402


def pct(values, q):
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


class _Recorder(Subscriber):
    """Writes frames with cameras at 15 Hz to a real frame store (no DB)."""

    def __init__(self, root: Path) -> None:
        from storage.framestore import FrameStore

        self.store = FrameStore(root)
        self.writer = None
        self.n = 0

    def on_episode_start(self, spec, first):
        self.writer = self.store.open_writer(spec.episode_id)

    def on_step(self, r):
        self.writer.append(r.frame)  # the loop's frame, as the station's recorder stores it
        self.n += 1

    def on_episode_end(self, summary):
        self.writer.close()


def realtime_lateness(seconds: float) -> None:
    backend = SimBackend(SimConfig(cameras=CAMERA_NAMES, image_size=(224, 224)))
    backend.connect()
    with tempfile.TemporaryDirectory() as tmp:
        rec = _Recorder(Path(tmp))
        loop = StationLoop(backend, policy=WeakExpertPolicy(backend, failure_rate=0.0),
                           config=StationConfig(control_hz=60.0, record_camera_hz=15.0, max_episode_s=seconds),
                           subscribers=[rec])
        loop.stats.late_ms.clear()
        summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=1, episode_id=1))
        late = loop.stats.late_ms
        loop.stop()
        frames = rec.store.reader(1)
        cams = int(np.sum(~np.isnan(frames.camera_times("overhead"))))
    backend.close()
    print(f"[1] real-time loop, 60 Hz, 3 cameras 224x224 recorded at 15 Hz, runner inferring ({seconds:.0f} s):")
    print(f"    lateness p50 {pct(late, 50):.2f} ms, p99 {pct(late, 99):.2f} ms, "
          f"late ticks {summary.late_ticks / max(1, summary.length):.1%}, dropped {summary.dropped_ticks}, "
          f"stalls {summary.stall_ticks}; {summary.length} frames, {cams} overhead frames recorded")


def per_tick_cost() -> None:
    backend = SimBackend(SimConfig())
    backend.connect()
    backend.reset(0)
    hold = backend.current_action()
    n = 600
    t = time.perf_counter()
    for _ in range(n):
        backend.act(hold)
    bare = (time.perf_counter() - t) / n
    loop = StationLoop(backend, policy=WeakExpertPolicy(backend, failure_rate=0.0),
                       config=StationConfig(control_hz=60.0, realtime=False, max_episode_s=n / 60))
    t = time.perf_counter()
    summary = loop.run_episode(EpisodeSpec(mode=ArbitrationMode.EVAL, seed=0))
    station = (time.perf_counter() - t) / summary.length
    loop.stop()
    backend.close()
    print(f"[2] per tick: bare control step {bare * 1e3:.3f} ms, station tick {station * 1e3:.3f} ms "
          f"(ratio {station / bare:.2f}; the station tick includes the weak policy's expert roll-outs)")


def episodes_per_minute(n: int) -> None:
    backend = SimBackend(SimConfig(episode_seconds=40))
    backend.connect()
    loop = StationLoop(backend, policy=WeakExpertPolicy(backend, failure_rate=0.5),
                       human=RacOperator(backend, OperatorConfig(patience_s=8)),
                       config=StationConfig(control_hz=60.0, realtime=False, max_episode_s=40))
    t = time.perf_counter()
    frames = 0
    for i in range(n):
        frames += loop.run_episode(EpisodeSpec(mode=ArbitrationMode.RAC, seed=i)).length
    wall = time.perf_counter() - t
    loop.stop()
    backend.close()
    print(f"[3] headless RaC scripted episodes: {n / wall * 60:.1f} episodes/min "
          f"({frames / wall:.0f} frames/s, {frames / wall / 60:.1f}x real time)")


def teleop_latency(messages: int) -> None:
    backend = SimBackend(SimConfig())
    backend.connect()
    device = WebXRTeleopDevice()
    device.connect()
    applied: list[tuple[float, float]] = []  # (commanded x, time applied)

    class Watch(Subscriber):
        def on_step(self, r):
            applied.append((float(r.frame.action[7]), time.perf_counter()))

    loop = StationLoop(backend, policy=WeakExpertPolicy(backend, failure_rate=0.0), human=TeleopInput(device),
                       config=StationConfig(control_hz=60.0, max_episode_s=messages / 60 + 5), subscribers=[Watch()])
    loop.start()
    loop.start_episode(EpisodeSpec(mode=ArbitrationMode.HG_DAGGER, seed=0))
    time.sleep(0.3)
    sent: list[tuple[float, float]] = []
    for k in range(messages):
        x = 0.0005 * k
        msg = {"seq": k, "t_client": k / 60, "right": {"pose": {"position": [x, 0, 0], "quaternion": [0, 0, 0, 1]},
                                                       "buttons": {"grip": True, "trigger": 0.0}}}
        sent.append((x, time.perf_counter()))
        device.submit(msg)
        time.sleep(1 / 72)
    loop.request(Event.OPERATOR_ABORT)
    time.sleep(0.3)
    loop.stop()
    backend.close()
    # latency: from a message to the first applied tick whose right-arm x moved by that message's increment
    ticks = np.array(applied)
    lat = []
    base = None
    for x, t_sent in sent[5:]:
        after = ticks[ticks[:, 1] >= t_sent]
        if base is None:
            base = ticks[ticks[:, 1] < t_sent][-1, 0] - sent[4][0]
        hit = after[after[:, 0] >= base + x - 1e-9]
        if len(hit):
            lat.append((hit[0, 1] - t_sent) * 1e3)
    print(f"[4] teleop message -> applied action: p50 {pct(lat, 50):.1f} ms, p99 {pct(lat, 99):.1f} ms "
          f"({len(lat)} messages; one control period is 16.7 ms)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()
    realtime_lateness(args.seconds)
    per_tick_cost()
    episodes_per_minute(args.episodes)
    teleop_latency(240)


if __name__ == "__main__":
    main()
