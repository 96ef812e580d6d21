"""Camera streams kept as video: the frame store's codec settings, the encoder and a random-access decoder.

A compacted episode keeps each camera as one MP4 file holding one H.264 picture per recorded image
(cameras run slower than the control loop, so frames without an image have no picture; the Arrow
columns ``camera.<name>.t`` still say which frames had one). Pictures are numbered 0, 1, 2, ... in
the order they were captured; :class:`VideoStream` returns picture ``k`` as uint8 RGB.

Why these settings (600 ticks of the sim task's three 224x224 cameras rendered by the scripted
expert, an image on every 60 Hz tick, each video made from the store's JPEGs as compaction makes it;
sizes and PSNR do not depend on the machine's load; a random read is the CPU time to decode one
frame's three pictures through :class:`VideoStream`, all rows measured in one run on the loaded
2-core machine). "Render" is the image the camera rendered: the JPEG (quality 90, 4:2:0) is itself
36.7 dB from it on average (31.7 at worst), and no video made from the JPEG gets closer than that:

| libx264 "faster", no B-frames | KB per frame of 3 | against the render (mean, min) | against the JPEG (mean, min) | random read |
|---|---|---|---|---|
| yuv420p, CRF 17, keyframe every 16 (the previous choice) | 1.98 | 34.4, 29.9 dB | 38.8, 35.1 dB | 2.39 ms |
| yuv420p (chroma averaged), CRF 17, every 16, fastdecode | 2.12 | 34.9, 30.1 dB | 39.4, 35.0 dB | 1.17 ms |
| yuv444p, CRF 17, every 16, fastdecode | 2.18 | 36.1, 31.4 dB | 41.0, 35.6 dB | 1.43 ms |
| **yuv444p, CRF 17, every 12, fastdecode** | **2.36** | **36.1, 31.5 dB** | **41.0, 35.8 dB** | **1.23 ms** |
| yuv444p, CRF 18, every 8, fastdecode | 2.50 | 35.9, 31.4 dB | 40.2, 35.2 dB | 0.99 ms |

On the same machine LeRobot's own ``LeRobotDataset`` (lerobot 0.4.4, SVT-AV1 CRF 30 with a keyframe
every 2, read with torchcodec) read a random frame of these cameras at about 380 frames per CPU
second, the video form of this store at 756 with these settings.

- **H.264**: libx264 encodes several times faster than SVT-AV1 on one core, decodes fast, and is a
  codec ``rac export lerobot`` writes, so an export copies the packets instead of re-encoding.
- **yuv444p**: the JPEG already halves the chroma; a 4:2:0 video halves it again on another grid,
  which keeps it near 35 dB from the render whatever the CRF (CRF 12: 35.2 dB at 3.5 KB per frame).
  Full chroma stays within 0.6 dB of the JPEG for a few percent more bytes. LeRobot's encoder
  config takes any pixel format the encoder has and its decoders (torchcodec, PyAV) read 4:4:4;
  web browsers do not play H.264 4:4:4 (why LeRobot records 4:2:0), which only matters for an
  exported dataset shown in a web viewer.
- **CRF 17, preset "faster"**: every picture stays at least 35 dB from its source JPEG (CRF 19 dips
  to 34.7); "faster" gets 0.6 dB more than "veryfast" at the same size for a third more encode time.
- **tune fastdecode** (CAVLC instead of CABAC, no deblocking): decoding takes half the CPU for
  about 7% more bytes at the same PSNR; random training reads are mostly decoding.
- **A keyframe every 12 pictures, no B-frames**: a random read decodes from the keyframe at or
  before the picture, 6.5 pictures on average; reading in order decodes one picture per image.
  Every 16 saves 8% of the bytes for 16% more time per random read; every 8 reads faster still
  but needs CRF 18 to stay near the size budget (2.6 KB per frame), and its worst picture is then
  only 35.2 dB from its JPEG. Keyframes come every GOP pictures (no scene-cut keyframes) and there
  are no B-frames, so decode order is picture order and any range can be copied into another file
  from the keyframe before it (the LeRobot export's remux).
- Decoded 4:4:4 pictures become RGB through OpenCV with the BT.601 limited-range matrix that
  libswscale applies to such untagged video (within 1 of it per channel), about 8x faster than
  libswscale's 4:4:4 path, which cost more than decoding the picture.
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
import av.video.reformatter
import cv2
import numpy as np

from rac_core.errors import RacError

CODEC = "h264"  # codec of the stored camera videos (ffmpeg's and LeRobot's name for it)
ENCODER = "libx264"  # the PyAV encoder writing it
CRF = 17  # libx264 constant rate factor (0-51, lower: better quality, larger files)
GOP = 12  # pictures from one keyframe to the next (random reads decode up to GOP - 1 extra pictures)
PRESET = "faster"  # libx264 speed preset: encoding speed against file size
TUNE = "fastdecode"  # libx264 tuning: CAVLC, no deblocking (half the decode time, 7-12% more bytes)
PIX_FMT = "yuv444p"  # full chroma: the JPEG's 4:2:0 is not subsampled a second time (LeRobot's decoders read it)
ENCODER_OPTIONS = {
    "crf": str(CRF),
    "preset": PRESET,
    "tune": TUNE,
    "g": str(GOP),
    "keyint_min": str(GOP),  # keyframes exactly every GOP pictures ...
    "sc_threshold": "0",  # ... and none at scene cuts
    "bf": "0",  # no B-frames: decode order is picture order (copyable ranges, no decoder delay)
}
# BT.601 limited-range Y'CbCr to RGB, the matrix libswscale applies to untagged video: rgb = M @ yuv + offset
_YUV_TO_RGB = np.array([[1.164383, 0.0, 1.596027], [1.164383, -0.391762, -0.812968], [1.164383, 2.017232, 0.0]],
                       np.float32)
_YUV_TO_RGB_AFFINE = np.hstack([_YUV_TO_RGB, -_YUV_TO_RGB @ np.array([[16.0], [128.0], [128.0]], np.float32)])
_BT601_OR_UNTAGGED = {2, 5, 6}  # AVCOL_SPC_UNSPECIFIED, BT470BG, SMPTE170M: where that matrix applies
VERIFY_MIN_PSNR_DB = 28.0  # a decoded picture this far from its source image (dB) fails the check


class VideoCheckFailed(RacError):
    """A written video does not decode back to its source images (count, size or PSNR)."""


def psnr_db(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of two uint8 images of one shape; 99 dB when identical."""
    diff = a.astype(np.int16) - b.astype(np.int16)
    mse = float(np.mean(diff.astype(np.float32) ** 2))
    return 99.0 if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def to_rgb(frame: av.VideoFrame) -> np.ndarray:
    """A decoded picture as uint8 HxWx3 RGB: OpenCV for the 4:4:4 pictures :class:`VideoEncoder` writes
    (libswscale's 4:4:4 conversion costs more than decoding the picture), libswscale otherwise."""
    if (frame.format.name != "yuv444p" or frame.color_range == av.video.reformatter.ColorRange.JPEG
            or frame.colorspace not in _BT601_OR_UNTAGGED):
        return frame.to_ndarray(format="rgb24")
    h, w = frame.height, frame.width
    planes = [np.frombuffer(p, np.uint8, count=h * p.line_size).reshape(h, p.line_size)[:, :w] for p in frame.planes]
    return cv2.transform(cv2.merge(planes), _YUV_TO_RGB_AFFINE)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class VideoEncoder:
    """Writes uint8 RGB images of one size to an MP4 file, one H.264 picture each (:data:`PIX_FMT`).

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
            self.pix_fmt = stream.codec_context.pix_fmt  # what the pictures decode to, e.g. "yuv444p"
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
            return to_rgb(frames[-1])

    def __iter__(self) -> Iterator[np.ndarray]:
        for k in range(len(self.packets)):
            yield self.image(k)
