"""Frame-store throughput: frames/s written with three 224x224 JPEG cameras plus state per frame,
the per-frame cost of ``append`` on the caller's (control loop's) thread, and random-access
read rates for training readers.

Baseline measured in the same run: encoding the three JPEGs of a frame on one thread with
nothing else (the work the background writer cannot avoid), so the writer's ratio to it
shows what chunking, Arrow and fsync cost on top.

Usage: python bench/bench_framestore.py [--frames 600] [--chunk-size 60]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from rac_core.vocabulary import Actor, SegmentKind
from storage.framestore import CAMERA_NAMES, Frame, FrameStore, _encode_jpeg

SIZE = 224  # camera width and height (pixels)
STATE_DIM = 40  # proprioception entries
PRIVILEGED_DIM = 21  # object pose entries (sim)
LOOP_HZ = 60.0  # control rate of the paced run (Hz)


def scene(i: int, cam: int, rng: np.random.Generator) -> np.ndarray:
    """A rendered-looking image: smooth shading, a moving object, mild sensor noise."""
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    img = np.empty((SIZE, SIZE, 3), np.float32)
    img[..., 0] = 90 + 60 * x / SIZE
    img[..., 1] = 80 + 50 * y / SIZE + 20 * cam
    img[..., 2] = 120 - 40 * (x + y) / (2 * SIZE)
    cx, cy = 112 + 60 * np.cos(i / 30 + cam), 112 + 60 * np.sin(i / 30)
    mask = (x - cx) ** 2 + (y - cy) ** 2 < 18**2
    img[mask] = (200, 40, 40)
    img += rng.normal(0, 3, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def make_frames(n: int) -> list[Frame]:
    rng = np.random.default_rng(0)
    images = [[scene(i, c, rng) for c in range(3)] for i in range(min(n, 120))]
    frames = []
    for i in range(n):
        cams = images[i % len(images)]
        frames.append(
            Frame(
                frame_index=i,
                t_wall=time.time(),
                t_sim=i / LOOP_HZ,
                state=rng.standard_normal(STATE_DIM).astype(np.float32),
                action=rng.standard_normal(14).astype(np.float32),
                actor=Actor.POLICY,
                segment=SegmentKind.POLICY,
                privileged=rng.standard_normal(PRIVILEGED_DIM).astype(np.float32),
                cameras=dict(zip(CAMERA_NAMES, cams, strict=True)),
                camera_times={name: time.time() for name in CAMERA_NAMES},
            )
        )
    return frames


def percentiles(samples_ns: list[int]) -> str:
    us = np.array(samples_ns) / 1000
    return f"p50 {np.percentile(us, 50):7.1f} us  p99 {np.percentile(us, 99):7.1f} us  max {us.max():8.1f} us"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="frames per write run")
    parser.add_argument("--chunk-size", type=int, default=60, help="frames per fsync'd chunk")
    parser.add_argument("--reads", type=int, default=600, help="random frame reads")
    args = parser.parse_args()
    frames = make_frames(args.frames)

    # Baseline: JPEG-encode three cameras per frame, one thread, no storage.
    start = time.perf_counter()
    jpeg_bytes = 0
    for f in frames:
        for image in f.cameras.values():
            jpeg_bytes += len(_encode_jpeg(image))
    encode_s = time.perf_counter() - start
    encode_fps = len(frames) / encode_s
    print(f"baseline  JPEG encode only (3 x {SIZE}x{SIZE}):   {encode_fps:8.1f} frames/s  "
          f"({jpeg_bytes / len(frames) / 1024:.1f} KiB of JPEG per frame)")

    with tempfile.TemporaryDirectory() as tmp:
        store = FrameStore(Path(tmp), chunk_size=args.chunk_size)

        # Flat out: append as fast as possible, then wait for the last commit.
        append_ns: list[int] = []
        start = time.perf_counter()
        writer = store.open_writer(1)
        for f in frames:
            t0 = time.perf_counter_ns()
            writer.append(f)
            append_ns.append(time.perf_counter_ns() - t0)
        appended_s = time.perf_counter() - start
        writer.close()
        total_s = time.perf_counter() - start
        write_fps = len(frames) / total_s
        print(f"writer    flat out, chunk {args.chunk_size:3d}, fsync'd:     {write_fps:8.1f} frames/s  "
              f"(x{write_fps / encode_fps:.2f} of baseline; appends done after {appended_s * 1000:.0f} ms)")
        print(f"append    caller's thread, flat out:        {percentiles(append_ns)}")

        # Paced like the control loop: one frame per tick at LOOP_HZ.
        paced = frames[: min(len(frames), int(LOOP_HZ * 3))]
        paced_ns: list[int] = []
        writer = store.open_writer(2)
        next_tick = time.perf_counter()
        for f in paced:
            next_tick += 1 / LOOP_HZ
            t0 = time.perf_counter_ns()
            writer.append(f)
            paced_ns.append(time.perf_counter_ns() - t0)
            time.sleep(max(0.0, next_tick - time.perf_counter()))
        lag = writer.pending_frames
        writer.close()
        print(f"append    caller's thread at {LOOP_HZ:.0f} Hz:         {percentiles(paced_ns)}  "
              f"({lag} frames not yet committed at the last tick; up to one chunk is normal)")
        ratio = LOOP_HZ / write_fps
        print(f"headroom  writer busy {100 * ratio:.1f}% of the time at {LOOP_HZ:.0f} Hz")

        # Training reads: random frames, with and without decoding the three cameras.
        reader = store.reader(1)
        order = np.random.default_rng(1).integers(0, len(reader), args.reads)
        reader.frame(0)
        start = time.perf_counter()
        for i in order:
            reader.frame(int(i))
        decoded_fps = args.reads / (time.perf_counter() - start)
        fresh = store.reader(1)  # cold cache: chunks are opened and decoded on first touch
        start = time.perf_counter()
        for i in order:
            fresh.frame(int(i), decode_cameras=False)
        plain_fps = args.reads / (time.perf_counter() - start)
        start = time.perf_counter()
        for _ in range(10):
            store.reader(1).column("state")
        column_ms = (time.perf_counter() - start) / 10 * 1000
        print(f"reader    random frame(i), 3 cameras decoded: {decoded_fps:8.1f} frames/s")
        print(f"reader    random frame(i), no decode (cold):  {plain_fps:8.1f} frames/s")
        print(f"reader    column('state') of {len(reader)} frames, fresh reader: {column_ms:.1f} ms")


if __name__ == "__main__":
    main()
