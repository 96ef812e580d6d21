"""Frame-store benchmark: the live JPEG path, compaction into video, and reads of both forms, on the
same frames (by default the sim task's three 224x224 cameras rendered on every 60 Hz tick).

Prints, in one run:

1. writer: frames/s flat out and the caller's ``append`` cost (p50/p99) with three JPEG cameras,
   against JPEG-encoding alone (the work the writer cannot avoid);
2. bytes per frame of three cameras in JPEG form and after compaction (``storage.compaction``),
   and per image at 15 Hz (every 4th image) against LeRobot's encoder at that rate (PyAV with
   LeRobot's defaults: libsvtav1, CRF 30, a keyframe every 2 frames, preset 12, yuv420p);
3. transcode speed: frames/s of three cameras compacted on one core (x264 runs one thread);
4. decoded image error: PSNR of the video pictures against the rendered source images (and
   against the JPEGs they were made from);
5. reads: a random frame with its three images decoded, and frames read in order, JPEG form
   against video form, and LeRobot's PyAV read path (a container opened per query, seek to the
   keyframe, decode to the frame) on the LeRobot-encoded files of the same images; where lerobot
   is importable, also the real ``LeRobotDataset`` (its own recording of the same images, read
   with its default decoder, torchcodec where installed, one cached decoder per file): the ratio
   against it is the one that counts, the PyAV path is a proxy for where lerobot is not installed;
6. append p50/p99 and late 60 Hz ticks while a transcoder process (nice 19) compacts a backlog;
7. the codec table behind ``storage.video``'s choice: bytes per image, encode and random-read
   cost (CPU time, decoded through ``storage.video.VideoStream``), PSNR against the JPEGs and the
   renders, for a few settings.

Usage: MUJOCO_GL=egl python bench/bench_framestore.py [--frames 600] [--synthetic] [--reads 300]
With the real LeRobotDataset rows: bench/with_lerobot.sh python bench/bench_framestore.py
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from rac_core.vocabulary import Actor, SegmentKind
from storage.compaction import TranscoderProcess, compact_episode, store_status
from storage.framestore import CAMERA_NAMES, Frame, FrameStore, decode_jpeg, encode_jpeg
from storage.video import CRF, ENCODER_OPTIONS, GOP, PIX_FMT, PRESET, VideoStream, psnr_db

SIZE = 224  # camera width and height (pixels)
STATE_DIM = 40  # proprioception entries
PRIVILEGED_DIM = 21  # object pose entries (sim)
LOOP_HZ = 60.0  # control rate (Hz)
LATE_MS = 2.0  # a tick this late (ms) counts as late, as the station's loop counts it
LEROBOT = ("libsvtav1", {"crf": "30", "g": "2", "preset": "12", "svtav1-params": "lp=1"}, "yuv420p")  # its defaults
_PLAIN = {k: v for k, v in ENCODER_OPTIONS.items() if k != "tune"}  # without fastdecode
CODEC_TABLE = {  # label -> (encoder, options, pixel format)
    "AV1 CRF 30 4:2:0, keyframe every 2 (LeRobot)": LEROBOT,
    f"H.264 CRF {CRF} {PIX_FMT}, keyframe every {GOP} (ours)": ("libx264", dict(ENCODER_OPTIONS), PIX_FMT),
    "H.264 CRF 17 4:2:0, every 16, no fastdecode (before)": (
        "libx264", {**_PLAIN, "crf": "17", "g": "16", "keyint_min": "16"}, "yuv420p"),
    "H.264 CRF 17 4:2:0, every 16, fastdecode": (
        "libx264", {**ENCODER_OPTIONS, "crf": "17", "g": "16", "keyint_min": "16"}, "yuv420p"),
    f"H.264 CRF 17 {PIX_FMT}, every 16, fastdecode": (
        "libx264", {**ENCODER_OPTIONS, "crf": "17", "g": "16", "keyint_min": "16"}, PIX_FMT),
    f"H.264 CRF 18 {PIX_FMT}, every 8, fastdecode": (
        "libx264", {**ENCODER_OPTIONS, "crf": "18", "g": "8", "keyint_min": "8"}, PIX_FMT),
}


def rendered(n: int) -> np.ndarray:
    """``n`` ticks of the sim task driven by the scripted expert: (n, 3, SIZE, SIZE, 3) uint8.

    The backend's render process draws them, as on a station: EGL in this process would load Mesa's
    LLVM (llvmpipe), and lerobot's import of torch._dynamo then loads Triton's own LLVM, whose
    initializers bind to Mesa's copy and crash the process (a segmentation fault).
    """
    from rac_core.sim.env import SimBackend, SimConfig
    from rac_core.sim.expert import ScriptedExpert

    backend = SimBackend(SimConfig(cameras=CAMERA_NAMES, image_size=(SIZE, SIZE), sync_images=True))
    out = np.empty((n, len(CAMERA_NAMES), SIZE, SIZE, 3), np.uint8)
    with backend:
        backend.reset(seed=3)
        expert = ScriptedExpert(backend, seed=3)
        for i in range(n):
            obs = backend.observe()  # waits for the frames of this tick's state
            for k, cam in enumerate(CAMERA_NAMES):
                out[i, k] = obs.images[cam]
            backend.act(expert.act(obs))
    return out


def synthetic(n: int) -> np.ndarray:
    """Smooth shading and a moving disc per camera (no MuJoCo needed)."""
    y, x = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    out = np.empty((n, len(CAMERA_NAMES), SIZE, SIZE, 3), np.uint8)
    for i in range(n):
        for c in range(len(CAMERA_NAMES)):
            img = np.stack([90 + 60 * x / SIZE, 80 + 50 * y / SIZE + 20 * c, 120 - 40 * (x + y) / (2 * SIZE)], -1)
            cx, cy = 112 + 60 * np.cos(i / 30 + c), 112 + 60 * np.sin(i / 30)
            img[(x - cx) ** 2 + (y - cy) ** 2 < 18**2] = (200, 40, 40)
            out[i, c] = img.astype(np.uint8)
    return out


def frame(i: int, images: np.ndarray | None, rng: np.random.Generator, t0: float) -> Frame:
    cams = {} if images is None else dict(zip(CAMERA_NAMES, images, strict=True))
    return Frame(
        frame_index=i, t_wall=t0 + i / LOOP_HZ, t_sim=i / LOOP_HZ,
        state=rng.standard_normal(STATE_DIM).astype(np.float32), action=rng.standard_normal(14).astype(np.float32),
        actor=Actor.POLICY, segment=SegmentKind.POLICY,
        privileged=rng.standard_normal(PRIVILEGED_DIM).astype(np.float32),
        cameras=cams, camera_times={name: t0 + i / LOOP_HZ for name in cams},
    )


def record(store: FrameStore, episode_id: int, images: np.ndarray, every: int = 1) -> list[int]:
    """Write an episode (images on every ``every``-th tick) flat out; returns the append times (ns)."""
    rng = np.random.default_rng(episode_id)
    times = []
    with store.open_writer(episode_id) as writer:
        for i in range(len(images)):
            f = frame(i, images[i] if i % every == 0 else None, rng, 1.7e9)
            t = time.perf_counter_ns()
            writer.append(f)
            times.append(time.perf_counter_ns() - t)
    return times


def pct(samples_ns: list[int]) -> str:
    us = np.array(samples_ns) / 1000
    return f"p50 {np.percentile(us, 50):7.1f} us  p99 {np.percentile(us, 99):7.1f} us  max {us.max():8.1f} us"


def episode_bytes(store: FrameStore, episode_id: int) -> int:
    return sum(p.stat().st_size for p in store.episode_dir(episode_id).iterdir() if p.name != ".lock")


def encode_file(path: Path, images: np.ndarray, encoder: str, options: dict[str, str], pix_fmt: str) -> float:
    """Encode ``images`` (n, H, W, 3) with ``encoder``; returns the CPU seconds it took."""
    start = time.process_time()
    with av.open(str(path), "w") as container:
        stream = container.add_stream(encoder, rate=60, options=dict(options))
        stream.width, stream.height, stream.pix_fmt = SIZE, SIZE, pix_fmt
        stream.codec_context.thread_count = 1
        for k, rgb in enumerate(images):
            f = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
            f.pts, f.time_base = k, Fraction(1, 60)
            for packet in stream.encode(f):
                container.mux(packet)
        for packet in stream.encode(None):
            container.mux(packet)
    return time.process_time() - start


def lerobot_style_read(path: Path, k: int) -> np.ndarray:
    """What LeRobot's PyAV backend does for one query: open, seek to the keyframe, decode up to it."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        container.seek(max(0, round(k / 60 / stream.time_base) - 1), backward=True, any_frame=False, stream=stream)
        for f in container.decode(stream):
            if f.pts is not None and f.pts * stream.time_base >= k / 60 - 1e-4:
                return f.to_ndarray(format="rgb24")
    raise RuntimeError(f"picture {k} not found")


def lerobot_dataset(root: Path, images: np.ndarray):  # noqa: ANN201 - lerobot is optional here
    """The same images recorded by LeRobot itself (``LeRobotDataset.create``, its default encoder) and
    opened again for reading as a training run would."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {f"observation.images.{cam}": {"dtype": "video", "shape": (SIZE, SIZE, 3),
                                              "names": ["height", "width", "channels"]} for cam in CAMERA_NAMES}
    features["observation.state"] = {"dtype": "float32", "shape": (STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (14,), "names": None}
    recording = LeRobotDataset.create("local/bench-framestore", fps=int(LOOP_HZ), features=features, root=root)
    rng = np.random.default_rng(0)
    for tick in images:
        row = {f"observation.images.{cam}": tick[k] for k, cam in enumerate(CAMERA_NAMES)}
        row["observation.state"] = rng.standard_normal(STATE_DIM).astype(np.float32)
        row["action"] = rng.standard_normal(14).astype(np.float32)
        recording.add_frame({**row, "task": "bench"})
    recording.save_episode()
    recording.finalize()
    return LeRobotDataset("local/bench-framestore", root=root)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=600, help="ticks of three cameras")
    parser.add_argument("--synthetic", action="store_true", help="synthetic images instead of sim renders")
    parser.add_argument("--reads", type=int, default=300, help="random frame reads per form")
    parser.add_argument("--chunk-size", type=int, default=60, help="frames per fsync'd chunk")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")  # off-screen rendering, as the Makefile sets it
    n = args.frames
    started = time.perf_counter()
    images = synthetic(n) if args.synthetic else rendered(n)
    print(f"frames    {n} ticks x 3 cameras {SIZE}x{SIZE}, {'synthetic' if args.synthetic else 'sim task renders'}"
          f" ({time.perf_counter() - started:.0f} s to make); load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cores")

    # 1. the live path
    start = time.perf_counter()
    jpeg = [[encode_jpeg(im) for im in tick] for tick in images]
    encode_fps = n / (time.perf_counter() - start)
    jpeg_sources = [[decode_jpeg(b) for b in tick] for tick in jpeg]
    tmp = Path(tempfile.mkdtemp(prefix="bench-framestore-"))
    try:
        store = FrameStore(tmp / "frames", chunk_size=args.chunk_size)
        start = time.perf_counter()
        appends = record(store, 1, images)
        write_fps = n / (time.perf_counter() - start)
        print(f"writer    flat out: {write_fps:7.1f} frames/s (JPEG encoding alone {encode_fps:.1f}); append {pct(appends)}")
        for e in (2, 3):  # same frames: one stays JPEG for the read comparison, one is the backlog of (6)
            shutil.copytree(store.episode_dir(1), store.episode_dir(e))

        # 2-4. compaction
        jpeg_bytes = episode_bytes(store, 1)
        cpu, wall = time.process_time(), time.perf_counter()
        result = compact_episode(store, 1)
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        assert result is not None
        video_bytes = episode_bytes(store, 1)
        camera_bytes = sum(v["bytes"] for v in store.manifest(1)["videos"].values())
        print(f"size      bytes per frame: JPEG chunks {jpeg_bytes / n / 1024:.2f} KB, compacted {video_bytes / n / 1024:.2f} KB "
              f"({jpeg_bytes / video_bytes:.1f}x smaller), of which the 3 cameras' video {camera_bytes / n / 1024:.2f} KB "
              f"({camera_bytes / n / 3 / 1024:.3f} KB per image)")
        print(f"transcode {n / cpu:7.1f} frames/s of 3 cameras per CPU second ({n / wall:.1f} per wall second), "
              f"encode + decode-check, one thread")
        reader = store.reader(1)
        against_raw = [psnr_db(reader.camera(c, i), images[i, k]) for i in range(n) for k, c in enumerate(CAMERA_NAMES)]
        against_jpeg = [psnr_db(reader.camera(c, i), jpeg_sources[i][k]) for i in range(n)
                        for k, c in enumerate(CAMERA_NAMES)]
        jpeg_raw = [psnr_db(jpeg_sources[i][k], images[i, k]) for i in range(n) for k in range(3)]
        print(f"quality   PSNR of the video against the rendered images: mean {np.mean(against_raw):.2f} dB, "
              f"min {np.min(against_raw):.2f} (against the JPEGs: {np.mean(against_jpeg):.2f}, min "
              f"{np.min(against_jpeg):.2f}; the JPEGs themselves: {np.mean(jpeg_raw):.2f})")
        quarter = tmp / "q"
        q_store = FrameStore(quarter, chunk_size=args.chunk_size)
        record(q_store, 1, images, every=4)
        compact_episode(q_store, 1)
        q_images = store_status(q_store).images
        q_bytes = sum(v["bytes"] for v in q_store.manifest(1)["videos"].values())
        lerobot_files = {}
        le_bytes = 0
        for k, cam in enumerate(CAMERA_NAMES):
            path = tmp / f"lerobot15-{cam}.mp4"
            encode_file(path, images[::4, k], *LEROBOT)
            le_bytes += path.stat().st_size
            lerobot_files[cam] = tmp / f"lerobot60-{cam}.mp4"
            encode_file(lerobot_files[cam], images[:, k], *LEROBOT)
        le60 = sum(p.stat().st_size for p in lerobot_files.values())
        print(f"size 15Hz bytes per image: ours {q_bytes / q_images / 1024:.3f} KB, LeRobot's encoder "
              f"{le_bytes / q_images / 1024:.3f} KB (x{(q_bytes / q_images) / (le_bytes / q_images):.2f}); at 60 Hz "
              f"LeRobot's encoder gives {le60 / n / 1024:.2f} KB per frame of 3 cameras")

        # 5. reads
        order = np.random.default_rng(1).integers(0, n, args.reads)
        def timed(count: int, run) -> tuple[float, str]:  # noqa: ANN001 - frames/s of wall time, and the row text
            wall, cpu = time.perf_counter(), time.process_time()
            run()
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            return count / wall, f"{count / wall:7.1f} frames/s ({count / cpu:7.1f} per CPU s)"

        def rates(count: int, run) -> str:  # noqa: ANN001
            return timed(count, run)[1]

        for label, eid in (("JPEG ", 2), ("video", 1)):
            r = store.reader(eid)
            r.frame(0)
            rand = rates(args.reads, lambda r=r: [r.frame(int(i)) for i in order])
            r = store.reader(eid)
            seq = rates(n, lambda r=r: [r.frame(i) for i in range(n)])
            print(f"read      {label} form: random frame, 3 images decoded {rand}; in order {seq}")
        few = order[: max(1, args.reads // 3)]
        le_rand = rates(len(few), lambda: [lerobot_style_read(lerobot_files[c], int(i)) for i in few for c in CAMERA_NAMES])
        print(f"read      LeRobot's PyAV path on its AV1 files: random frame, 3 images {le_rand}")
        if importlib.util.find_spec("lerobot") is not None:
            dataset = lerobot_dataset(tmp / "lerobot", images)
            dataset[0]
            ours = store.reader(1)
            ours.frame(0)
            le_fps, le_real = timed(args.reads, lambda: [dataset[int(i)] for i in order])
            our_fps, again = timed(args.reads, lambda: [ours.frame(int(i)) for i in order])  # right after, same load
            print(f"read      LeRobotDataset ({dataset.video_backend}): random frame, 3 images {le_real}; "
                  f"video form right after it {again}: x{our_fps / le_fps:.2f} LeRobotDataset's")
        else:
            print("read      LeRobotDataset: lerobot is not installed here; the PyAV path above is only a proxy "
                  "(LeRobotDataset keeps one torchcodec decoder per file)")

        # 6. appends at 60 Hz while the transcoder works through a backlog on the other core
        with TranscoderProcess(store.root, poll_s=0.5) as transcoder:
            deadline = time.monotonic() + 60
            while transcoder.stats().images == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
            rng = np.random.default_rng(4)
            paced, late = [], 0
            ticks = int(LOOP_HZ * 5)
            with store.open_writer(4) as writer:
                origin = time.perf_counter()
                for i in range(ticks):
                    nominal = origin + i / LOOP_HZ
                    late += (time.perf_counter() - nominal) * 1000 > LATE_MS  # as the station counts a late tick
                    f = frame(i, images[i % n], rng, time.time())
                    t = time.perf_counter_ns()
                    writer.append(f)
                    paced.append(time.perf_counter_ns() - t)
                    time.sleep(max(0.0, nominal + 1 / LOOP_HZ - time.perf_counter()))
            s = transcoder.stats()
        print(f"append    at {LOOP_HZ:.0f} Hz beside the transcoder: {pct(paced)}; {late} of {ticks} ticks "
              f"late by > {LATE_MS:g} ms; transcoder {s.images} images at {s.images_per_s:.0f} images/s, "
              f"waited {s.waiting_s:.1f} s")

        # 7. the codec table
        print(f"codecs    on the same {n} ticks (CPU time, one thread):")
        for label, (encoder, options, pix_fmt) in CODEC_TABLE.items():
            size = cpu_s = 0.0
            rand_s, scores, raw = [], [], []
            for k, cam in enumerate(CAMERA_NAMES):
                path = tmp / f"table-{k}.mp4"
                cpu_s += encode_file(path, np.stack([s[k] for s in jpeg_sources]), encoder, options, pix_fmt)
                size += path.stat().st_size
                stream = VideoStream(path)
                scores += [psnr_db(stream.image(i), jpeg_sources[i][k]) for i in range(0, n, 5)]
                raw += [psnr_db(stream.image(i), images[i, k]) for i in range(0, n, 5)]
                probe = VideoStream(path)
                t = time.process_time()
                for i in order[:100]:
                    probe.image(int(i))
                rand_s.append((time.process_time() - t) / 100)
            print(f"  {label:52s} {size / n / 3 / 1024:6.3f} KB/image  encode {3 * n / cpu_s:6.0f} images/s  "
                  f"random read {1000 * np.mean(rand_s):5.2f} ms/image  PSNR {np.mean(scores):5.2f} dB against the JPEG "
                  f"(min {np.min(scores):5.2f}), {np.mean(raw):5.2f} against the render")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
