"""Simulator benchmark: control ticks/s vs raw ``mj_step``, render ms per camera, expert episodes per minute.

Prints:
* headless control ticks/s (``act`` + ``observe``: IK, substeps, detectors, observation) and the
  raw ``mj_step`` rate over the same physics expressed in ticks/s, with their ratio;
* control ticks/s with the three cameras on (render process, non-blocking) against headless;
* render ms per camera at 224x224 and 480x640, in-process and through the render process;
* scripted-expert episodes per minute headless, with their success.

Usage: ``python bench/bench_sim.py [--episodes N] [--ticks N]``.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from rac_core.sim import ScriptedExpert, SimBackend, SimConfig, run_episode  # noqa: E402
from rac_core.sim.renderer import InlineRenderer, RenderProcess  # noqa: E402
from rac_core.sim.scene import CAMERAS  # noqa: E402


def control_rate(backend: SimBackend, ticks: int) -> float:
    """Ticks/s of act + observe while the expert drives (the expert's own time excluded)."""
    obs = backend.reset(0)
    expert = ScriptedExpert(backend, seed=0)
    actions = []
    for _ in range(ticks):  # record a realistic action sequence first
        a = expert.act(obs)
        backend.act(a)
        obs = backend.observe()
        actions.append(a)
    backend.reset(0)
    t0 = time.perf_counter()
    for a in actions:
        backend.act(a)
        backend.observe()
    return ticks / (time.perf_counter() - t0)


def raw_step_rate(backend: SimBackend, ticks: int) -> float:
    """Raw mj_step over the same model and a comparable state, expressed as control ticks/s."""
    backend.reset(0)
    m, d = backend.physics.model, backend.physics.data
    n = ticks * backend.substeps
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return ticks / (time.perf_counter() - t0)


def render_ms(xml: str, qpos: np.ndarray, height: int, width: int, frames: int) -> tuple[float, float]:
    """(in-process ms per camera image, render-process ms per camera image)."""
    inline = InlineRenderer(xml, CAMERAS, height, width)
    inline.render(qpos)
    t0 = time.perf_counter()
    for _ in range(frames):
        inline.render(qpos)
    in_proc = (time.perf_counter() - t0) / (frames * len(CAMERAS)) * 1e3
    inline.close()
    rp = RenderProcess(xml, CAMERAS, height, width, len(qpos))
    rp.start()
    rp.wait_for(rp.submit(qpos, 0.0))
    t0 = time.perf_counter()
    for i in range(frames):
        rp.wait_for(rp.submit(qpos, float(i)))
    out_proc = (time.perf_counter() - t0) / (frames * len(CAMERAS)) * 1e3
    rp.close()
    return in_proc, out_proc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1200, help="control ticks per rate measurement")
    ap.add_argument("--episodes", type=int, default=10, help="expert episodes for the episodes/minute figure")
    ap.add_argument("--frames", type=int, default=30, help="frames per render measurement")
    ap.add_argument("--repeats", type=int, default=3, help="alternating repeats of the rate measurements (best kept)")
    args = ap.parse_args()

    headless = SimBackend()
    headless.connect()
    print(f"physics: dt={headless.physics.model.opt.timestep * 1e3:.3f} ms, {headless.substeps} substeps per tick "
          f"at {headless.control_hz:.0f} Hz")
    # Alternate the two measurements and keep the best of each, so that load from other
    # processes on the machine distorts the ratio as little as possible.
    ctl = raw = 0.0
    for _ in range(args.repeats):
        ctl = max(ctl, control_rate(headless, args.ticks))
        raw = max(raw, raw_step_rate(headless, args.ticks))
    print(f"control ticks/s headless (act+observe): {ctl:9.0f}")
    print(f"raw mj_step, as ticks/s (same physics): {raw:9.0f}")
    print(f"ratio control / raw mj_step:            {ctl / raw:9.3f}   ({ctl / headless.control_hz:.0f}x real time)")

    cams = SimBackend(SimConfig(cameras=CAMERAS, image_size=(224, 224)))
    cams.connect()
    ctl_cams = max(control_rate(cams, args.ticks) for _ in range(args.repeats))
    cams.close()
    print(f"control ticks/s, 3 cameras on (render process, non-blocking): {ctl_cams:9.0f}   "
          f"(ratio to headless {ctl_cams / ctl:.3f})")

    headless.reset(0)
    qpos = headless.physics.data.qpos.copy()
    for h, w in ((224, 224), (480, 640)):
        a, b = render_ms(headless.physics.xml, qpos, h, w, args.frames)
        print(f"render {w}x{h}: {a:7.2f} ms per camera in-process, {b:7.2f} ms per camera via render process")

    t0 = time.perf_counter()
    results = [run_episode(headless, seed, noise=0.0) for seed in range(args.episodes)]
    wall = time.perf_counter() - t0
    ok = sum(r.success for r in results)
    mean_s = float(np.mean([r.seconds for r in results]))
    print(f"expert episodes/min headless: {60 * len(results) / wall:7.1f}   "
          f"(success {ok}/{len(results)}, mean episode {mean_s:.1f} sim s, {wall / len(results):.2f} s wall each)")
    headless.close()


if __name__ == "__main__":
    main()
