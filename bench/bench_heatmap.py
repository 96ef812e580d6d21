"""Guidance-heatmap benchmark: tracker frames/s, heatmap build rate and overlay cost per frame.

A small MuJoCo scene (table, overhead camera, two coloured "grippers" moved through three
sub-tasks) is rendered and tracked:

- projection tracker (exact, from the gripper sites), frames/s;
- SAM2 video tracking on the CPU with randomly initialised weights at 512 px (frames and model
  input), frames/s — random weights cost the same as real ones but track nothing;
- with ``RAC_SAM2_CHECKPOINT`` set to a local checkpoint (``RAC_SAM2_CONFIG`` for its config):
  SAM2 with real weights, frames/s and mean pixel error against the projection;
- heatmap build rate, and overlay ms per frame at 224x224 and 480x640 against a baseline that
  colour-maps and blends from scratch every frame (what the precomputed layer saves).

Usage: ``MUJOCO_GL=egl python bench/bench_heatmap.py [--png OUT_DIR] [--sam2-frames N]``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("TQDM_DISABLE", "1")  # sam2's own per-frame progress bars

import cv2
import mujoco
import numpy as np

from rac_core.heatmap import HeatmapBuilder, HeatmapOverlay, HeatmapParams, encode_png
from rac_core.sim.renderer import gl_renderer
from rac_core.tracking import (
    ProjectionTracker,
    Sam2Tracker,
    camera_from_mujoco,
    prompts_from_projection,
)

SCENE = """
<mujoco>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="1024" offheight="1024"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom type="plane" size="2 2 0.01" rgba="0.45 0.42 0.38 1"/>
    <geom type="box" pos="0.15 0.1 0.02" size="0.03 0.03 0.02" rgba="0.9 0.9 0.9 1" contype="0" conaffinity="0"/>
    <geom type="box" pos="-0.2 -0.15 0.025" size="0.04 0.04 0.025" rgba="0.2 0.3 0.8 1" contype="0" conaffinity="0"/>
    <camera name="overhead" pos="0.0 -0.35 1.0" xyaxes="1 0 0 0 0.94 0.34" fovy="60"/>
    <body name="left" mocap="true" pos="-0.2 0.1 0.1">
      <geom type="box" size="0.02 0.035 0.015" rgba="0.9 0.2 0.2 1" contype="0" conaffinity="0"/>
      <site name="left_site"/>
    </body>
    <body name="right" mocap="true" pos="0.2 0.1 0.1">
      <geom type="box" size="0.02 0.035 0.015" rgba="0.2 0.8 0.3 1" contype="0" conaffinity="0"/>
      <site name="right_site"/>
    </body>
  </worldbody>
</mujoco>
"""

WAYPOINTS = {  # per sub-task, where each gripper goes (world x, y, z; metres)
    0: {"left": (-0.2, -0.15, 0.08), "right": (0.25, 0.25, 0.10)},
    1: {"left": (0.15, 0.10, 0.07), "right": (0.30, -0.05, 0.12)},
    2: {"left": (-0.05, 0.25, 0.10), "right": (0.05, -0.20, 0.08)},
}


def demo_trajectory(seed: int, frames_per_subtask: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Gripper site positions (N, 3) per gripper and the sub-task of each frame, with per-demo noise."""
    rng = np.random.default_rng(seed)
    world = {"left": [np.array([-0.25, 0.15, 0.15])], "right": [np.array([0.25, 0.15, 0.15])]}
    subtask = []
    for s in sorted(WAYPOINTS):
        for g in world:
            start = world[g][-1]
            goal = np.array(WAYPOINTS[s][g]) + np.r_[rng.normal(0, 0.02, 2), 0.0]
            for i in range(frames_per_subtask):
                a = 0.5 - 0.5 * np.cos(np.pi * min(1.0, i / (0.6 * frames_per_subtask)))
                world[g].append((1 - a) * start + a * goal + np.r_[rng.normal(0, 0.003, 3)])
        subtask += [s] * frames_per_subtask
    return {g: np.array(v[1:]) for g, v in world.items()}, np.array(subtask)


class Scene:
    """The bench scene with an overhead renderer at one resolution."""

    def __init__(self, height: int, width: int) -> None:
        self.model = mujoco.MjModel.from_xml_string(SCENE)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)
        self.renderer = gl_renderer(self.model, height, width)  # Triton first: SAM2 imports it later
        self.camera = camera_from_mujoco(self.model, self.data, "overhead", width, height)

    def render(self, world: dict[str, np.ndarray], frames: range | list[int]) -> list[np.ndarray]:
        out = []
        for i in frames:
            self.data.mocap_pos[0] = world["left"][i]
            self.data.mocap_pos[1] = world["right"][i]
            mujoco.mj_forward(self.model, self.data)
            self.renderer.update_scene(self.data, "overhead")
            out.append(self.renderer.render().copy())
        return out


def best_rate(fn, n_items: int, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return n_items / min(times)


def bench_projection(scene: Scene, frames: int) -> None:
    world, _ = demo_trajectory(0, frames // 3)
    n = len(world["left"])
    tracker = ProjectionTracker(scene.camera, world)
    fps = best_rate(lambda: tracker.track(None), n)
    print(f"projection tracker            : {fps:12,.0f} frames/s  ({n} frames x 2 grippers)")


def bench_sam2_random(size: int, n_frames: int, image_size: int | None) -> None:
    import torch

    scene = Scene(size, size)
    world, _ = demo_trajectory(1, 30)
    idx = list(range(0, 3 * n_frames, 3))[:n_frames]
    frames = scene.render(world, idx)
    sub_world = {g: w[idx] for g, w in world.items()}
    prompts = prompts_from_projection(scene.camera, sub_world, box_radius_m=0.04)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    tracker = Sam2Tracker(checkpoint=None, device="cpu", image_size=image_size)
    tracker.predictor  # noqa: B018 - build outside the timed part
    build = time.perf_counter() - t0
    t0 = time.perf_counter()
    tracks = tracker.track(frames, prompts)
    dt = time.perf_counter() - t0
    label = f"SAM2 cpu random {size}px/in {tracker.predictor.image_size}"
    print(
        f"{label:30s}: {len(tracks) / dt:12.2f} frames/s  ({len(tracks)} frames x 2 grippers, "
        f"build {build:.1f} s, torch threads {torch.get_num_threads()})"
    )


def bench_sam2_checkpoint(checkpoint: str, config: str, size: int, n_frames: int) -> None:
    scene = Scene(size, size)
    world, _ = demo_trajectory(2, max(1, n_frames // 3))
    frames = scene.render(world, range(len(world["left"])))
    reference = ProjectionTracker(scene.camera, world).track(frames)
    prompts = prompts_from_projection(scene.camera, world, box_radius_m=0.04)
    tracker = Sam2Tracker(config=config, checkpoint=checkpoint)
    tracker.predictor  # noqa: B018
    t0 = time.perf_counter()
    tracks = tracker.track(frames, prompts)
    dt = time.perf_counter() - t0
    both = tracks.valid & reference.valid
    err = np.linalg.norm(tracks.positions - reference.positions, axis=2)[both]
    print(
        f"SAM2 {tracker.device} checkpoint {size}px   : {len(tracks) / dt:12.2f} frames/s; pixel error vs projection "
        f"mean {err.mean():.2f}, median {np.median(err):.2f}, p95 {np.percentile(err, 95):.2f}; "
        f"valid {tracks.valid.mean():.0%}"
    )


def build_demo_heatmap(scene: Scene, episodes: int, frames_per_subtask: int):
    builder = HeatmapBuilder(
        (scene.camera.height, scene.camera.width),
        ["left", "right"],
        params=HeatmapParams(sigma_px=5.0, start_frames=3, margin_px=6, tracker="sim"),
    )
    t0 = time.perf_counter()
    n = 0
    for seed in range(episodes):
        world, subtask = demo_trajectory(seed, frames_per_subtask)
        tracks = ProjectionTracker(scene.camera, world).track(None)
        builder.add_episode(tracks, subtask)
        n += len(tracks)
    heatmap = builder.build(background=scene.render(demo_trajectory(0, frames_per_subtask)[0], [0])[0])
    for s in heatmap.subtasks:
        heatmap.map(s)
    dt = time.perf_counter() - t0
    h, w = heatmap.image_size
    print(
        f"heatmap build {h}x{w:<4d}        : {n / dt:12,.0f} frames/s  "
        f"({episodes} episodes, {n} frames, {dt * 1e3:.1f} ms)"
    )
    return heatmap


def naive_overlay(heatmap, frame: np.ndarray, subtask: int, opacity: float) -> np.ndarray:
    """Baseline: colour-map and blend from the heatmap every frame (no precomputed layer)."""
    heat = np.max([heatmap.map(subtask, g) for g in heatmap.grippers], axis=0)
    if heat.shape != frame.shape[:2]:
        heat = cv2.resize(heat, (frame.shape[1], frame.shape[0]))
    colour = cv2.cvtColor(cv2.applyColorMap((heat * 255).astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    a = (opacity * heat)[..., None]
    out = (frame.astype(np.float32) * (1 - a) + colour.astype(np.float32) * a).astype(np.uint8)
    if heat.shape == heatmap.image_size:
        for box in heatmap.start_boxes_of(subtask).values():
            cv2.rectangle(out, box[:2], box[2:], (255, 255, 255), 1)
    return out


def bench_overlay(heatmap, live: np.ndarray, png_dir: Path | None) -> None:
    overlay = HeatmapOverlay(heatmap, opacity=0.6)
    h, w = live.shape[:2]
    overlay.render(live, 1)  # the one-off layer for this sub-task and size
    reps = 2000 if h * w <= 224 * 224 else 500
    per = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(reps):
            overlay.render(live, 1)
        per.append((time.perf_counter() - t0) / reps)
    ours = min(per) * 1e3
    base = []
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps // 4):
            naive_overlay(heatmap, live, 1, 0.6)
        base.append((time.perf_counter() - t0) / (reps // 4))
    baseline = min(base) * 1e3
    print(
        f"overlay {h}x{w:<4d}               : {ours:9.3f} ms/frame  "
        f"(baseline per-frame colour map + float blend {baseline:.3f} ms, {baseline / ours:.1f}x faster)"
    )
    if png_dir is not None:
        png_dir.mkdir(parents=True, exist_ok=True)
        for s in heatmap.subtasks:
            (png_dir / f"overlay_{h}x{w}_subtask{s}.png").write_bytes(encode_png(overlay.render(live, s)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--png", type=Path, default=None, help="folder to write overlay PNGs into")
    ap.add_argument("--sam2-frames", type=int, default=6, help="frames SAM2 tracks on the CPU")
    ap.add_argument("--sam2-native", action="store_true", help="also run SAM2 at its native 1024 input")
    ap.add_argument("--episodes", type=int, default=20, help="demo episodes in the heatmap")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    scene224 = Scene(224, 224)
    bench_projection(scene224, frames=600)
    bench_sam2_random(512, args.sam2_frames, image_size=512)
    if args.sam2_native:
        bench_sam2_random(512, max(2, args.sam2_frames // 2), image_size=None)
    checkpoint = os.environ.get("RAC_SAM2_CHECKPOINT")
    if checkpoint:
        config = os.environ.get("RAC_SAM2_CONFIG", "configs/sam2.1/sam2.1_hiera_t.yaml")
        bench_sam2_checkpoint(checkpoint, config, 512, n_frames=60)
    else:
        print("SAM2 with real weights        : skipped (set RAC_SAM2_CHECKPOINT to a local checkpoint)")

    for height, width in ((224, 224), (480, 640)):
        scene = scene224 if (height, width) == (224, 224) else Scene(height, width)
        heatmap = build_demo_heatmap(scene, args.episodes, frames_per_subtask=60)
        live = scene.render(demo_trajectory(99, 60)[0], [70])[0]
        bench_overlay(heatmap, live, args.png)

if __name__ == "__main__":
    main()
