"""Camera streams kept as video: the frame store's codec settings, the encoder and a random-access decoder.

A compacted episode keeps each camera as one MP4 file holding one H.264 picture per recorded image
(cameras run slower than the control loop, so frames without an image have no picture; the Arrow
columns ``camera.<name>.t`` still say which frames had one). Pictures are numbered 0, 1, 2, ... in
the order they were captured; :class:`VideoStream` returns picture ``k`` as uint8 RGB.

Why these settings (``bench/bench_framestore.py``: 600 ticks of the sim task's three 224x224
cameras, an image on every 60 Hz tick; sizes and PSNR do not depend on the machine's load). The
source is what the store holds, the JPEG (quality 90, itself 36.7 dB from the rendered image);
"render" is the image the camera rendered:

| setting | KB per image, 60 Hz | PSNR against the JPEG (mean, min) | against the render | random read (CPU) |
|---|---|---|---|---|
| AV1 (libsvtav1 preset 12), CRF 30, keyframe every 2 (LeRobot's) | 1.93 | 38.2, 33.3 dB | 34.1 dB | 0.68 ms |
| H.264 (libx264 veryfast), CRF 21, keyframe every 16 | 0.44 | 37.1, 32.7 dB | 33.7 dB | 0.99 ms |
| **H.264 (libx264 faster), CRF 17, keyframe every 16** | **0.66** | **38.8, 35.1 dB** | **34.4 dB** | **1.25 ms** |
| H.264 (libx264 faster), CRF 17, keyframe every 30 | 0.55 | 38.9, 35.0 dB | 34.5 dB | 1.86 ms |

- **H.264**: at the same quality its files are smaller here than SVT-AV1's at LeRobot's settings
  (the sim's flat renders suit it), libx264 encodes 2-4x faster on one core (1,300 images/s CPU
  time for "faster" against 400-800 for SVT-AV1), the decoder is fast, and it is the codec
  ``rac export lerobot`` writes by default, so an export copies the packets instead of re-encoding.
- **CRF 17, preset "faster"**: every picture stays at least 35 dB from its source JPEG (CRF 21
  dips to 32.7), and as close to the render as the JPEG allows: the JPEG already costs 36.7 dB
  against it, so no video made from it gets much past 35 (LeRobot's AV1 from the same JPEGs:
  34.1). "faster" gets 0.6 dB more than "veryfast" at the same size for a third more encode time,
  "medium" 0.2 dB more for twice the time.
- **A keyframe every 16 pictures, no B-frames**: a random read decodes from the keyframe at or
  before the picture, 8.5 pictures on average (about 1 ms CPU for a 224x224 image), which keeps
  random training reads above LeRobot's; reading in order decodes one picture per image. Longer
  GOPs save little more (0.55 against 0.66 KB at 30) and cost half as much again per random read;
  a keyframe every 2 (LeRobot's) costs about 3x the bytes. Keyframes come every 16 pictures (no
  scene-cut keyframes) and there are no B-frames, so decode order is picture order and any range
  can be copied into another file from the keyframe before it (the LeRobot export's remux).
"""

from __future__ import annotations

import bisect
import mmap
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from rac_core.errors import RacError

CODEC = "h264"  # codec of the stored camera videos (ffmpeg's and LeRobot's name for it)
ENCODER = "libx264"  # the PyAV encoder writing it
CRF = 17  # libx264 constant rate factor (0-51, lower: better quality, larger files)
GOP = 16  # pictures from one keyframe to the next (random reads decode up to GOP - 1 extra pictures)
PRESET = "faster"  # libx264 speed preset: encoding speed against file size
PIX_FMT = "yuv420p"  # what every player and LeRobot's decoders read
ENCODER_OPTIONS = {
    "crf": str(CRF),
    "preset": PRESET,
    "g": str(GOP),
    "keyint_min": str(GOP),  # keyframes exactly every GOP pictures ...
    "sc_threshold": "0",  # ... and none at scene cuts
    "bf": "0",  # no B-frames: decode order is picture order (copyable ranges, no decoder delay)
}
VERIFY_MIN_PSNR_DB = 28.0  # a decoded picture this far from its source image (dB) fails the check


class VideoCheckFailed(RacError):
    """A written video does not decode back to its source images (count, size or PSNR)."""


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of two uint8 images of one shape; 99 dB when identical."""
    diff = a.astype(np.int16) - b.astype(np.int16)
    mse = float(np.mean(diff.astype(np.float32) ** 2))
    return 99.0 if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class VideoEncoder:
    """Writes uint8 RGB images of one size to an MP4 file, one H.264 picture each.

    ``fps`` only sets the file's nominal rate (what a player shows); pictures are numbered in
    order. ``close()`` flushes the encoder and fsyncs the file; it returns the file's size.
    """

    def __init__(self, path: Path, height: int, width: int, fps: int) -> None:
        self.path = Path(path)
        self.height, self.width = height, width
        self.fps = max(1, int(fps))
        self._container = av.open(str(self.path), "w")
        stream = self._container.add_stream(ENCODER, rate=self.fps, options=dict(ENCODER_OPTIONS))
        stream.width, stream.height, stream.pix_fmt = width, height, PIX_FMT
        stream.codec_context.time_base = Fraction(1, self.fps)
        stream.codec_context.thread_count = 1  # one core: the transcoder runs beside the control loop
        self._stream = stream
        self.pictures = 0
        self._closed = False

    def add(self, rgb: np.ndarray) -> None:
        """Encode the next picture."""
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self.pictures
        frame.time_base = Fraction(1, self.fps)
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.pictures += 1

    def close(self) -> int:
        """Finish the file durably (flushed and fsync'd); returns its size in bytes. Idempotent."""
        if not self._closed:
            self._closed = True
            for packet in self._stream.encode(None):
                self._container.mux(packet)
            self._container.close()
            _fsync_file(self.path)
        return self.path.stat().st_size

    def abort(self) -> None:
        """Stop without finishing; the caller removes the file."""
        if not self._closed:
            self._closed = True
            try:
                self._container.close()
            except Exception:  # noqa: BLE001 - a half-written file is removed anyway
                pass


@dataclass(frozen=True)
class Packet:
    """Where one picture's compressed bytes lie in its file."""

    offset: int  # byte offset in the file
    size: int  # bytes
    keyframe: bool  # decodable without the pictures before it


class VideoStream:
    """Random access to the pictures of one MP4 file written by :class:`VideoEncoder`.

    Opening demuxes the file once (each picture's offset, size and keyframe flag) and maps it
    into memory; ``image(k)`` decodes from the keyframe at or before ``k``, or straight on from
    the last decoded picture when ``k`` follows it (reads in order decode one picture each).
    Safe to share between threads (one decode at a time).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with av.open(str(self.path)) as container:
            stream = container.streams.video[0]
            self.codec = stream.codec_context.name
            self.height, self.width = stream.codec_context.height, stream.codec_context.width
            self.extradata = stream.codec_context.extradata
            self.packets = [Packet(int(p.pos), int(p.size), bool(p.is_keyframe))
                            for p in container.demux(stream) if p.size]
        self._keys = [k for k, p in enumerate(self.packets) if p.keyframe]
        if not self._keys or self._keys[0] != 0:
            raise VideoCheckFailed(f"{self.path.name} does not start with a keyframe", path=str(self.path))
        with open(self.path, "rb") as fh:
            self._map = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        self._decoder: av.CodecContext | None = None
        self._last: int | None = None  # picture the decoder produced last (None: start from a keyframe)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.packets)

    def packet_bytes(self, k: int) -> bytes:
        """The compressed bytes of picture ``k`` as stored (for copying into another file)."""
        p = self.packets[k]
        return self._map[p.offset:p.offset + p.size]

    def keyframe_at_or_before(self, k: int) -> int:
        """The picture a decode of ``k`` has to start from."""
        return self._keys[bisect.bisect_right(self._keys, k) - 1]

    def _new_decoder(self) -> av.CodecContext:
        ctx = av.CodecContext.create(self.codec, "r")
        ctx.extradata = self.extradata
        ctx.thread_count = 1  # frame threads would delay each picture by a frame per thread
        return ctx

    def _send(self, k: int) -> list[av.VideoFrame]:
        assert self._decoder is not None
        return self._decoder.decode(av.Packet(self.packet_bytes(k)))

    def image(self, k: int) -> np.ndarray:
        """Picture ``k`` as uint8 HxWx3 RGB."""
        if not 0 <= k < len(self.packets):
            raise IndexError(f"{self.path.name} has {len(self.packets)} pictures; no picture {k}")
        with self._lock:
            start = self.keyframe_at_or_before(k)
            if self._decoder is None:
                self._decoder = self._new_decoder()
            elif self._last is not None and start <= self._last < k:
                start = self._last + 1  # straight on: no keyframe between, fewer pictures to decode
            else:
                self._decoder.flush_buffers()
            self._last = None
            frames: list[av.VideoFrame] = []
            for j in range(start, k + 1):
                frames = self._send(j)
            if not frames:  # a decoder that holds pictures back: drain it, and start afresh next time
                frames = self._decoder.decode(None)
                self._decoder = None
            else:
                self._last = k
            if not frames:
                raise VideoCheckFailed(f"{self.path.name}: picture {k} did not decode", path=str(self.path))
            return frames[-1].to_ndarray(format="rgb24")

    def __iter__(self) -> Iterator[np.ndarray]:
        for k in range(len(self.packets)):
            yield self.image(k)
