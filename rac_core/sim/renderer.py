"""Off-screen camera rendering in a separate process, exchanging snapshots and frames via shared memory.

The control loop calls ``submit(qpos, t_sim)``, which copies the joint positions into a shared
request buffer and returns at once; the render process always renders the newest request
(older ones are skipped) and publishes the frames of every camera together with the sim time
they show. ``latest()`` copies the newest published frames out. Both buffers are guarded by
sequence locks (writer marks "in progress", reader retries a torn copy), so the control loop
never waits on rendering: at most it repeats a memcpy.

Rendering uses EGL (``MUJOCO_GL=egl``), with shadows, reflections and multisampling off.

Every GL context of the project is made here, by ``gl_renderer`` (``InlineRenderer`` and so the
render process use it), because of one ordering hazard: on Mesa's software EGL (llvmpipe) the
first context loads the system libLLVM into the process, and a later ``import triton`` (which
``torchvision``, ``torch._dynamo`` and lerobot pull in) then dies with a segmentation fault while
libtriton.so's static initializers run against Mesa's LLVM symbols. Loaded the other way round,
both work, so ``gl_renderer`` imports Triton first when it is installed. The product renders only
in the render process, which makes all its imports before its context and none after, so it alone
skips that import (0.3-0.4 s and about 75 MB per render process); code that renders in its own
process (tests, benches, tools) keeps it.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from rac_core.errors import RacError

log = logging.getLogger(__name__)

_HEADER = 2  # float64 slots before the payload: sequence number, sim time


class RenderError(RacError):
    """The render process failed to start or died."""


def _load_triton_first() -> None:
    """Import Triton, when installed, before this process makes a GL context (see the module docstring).

    Costs 0.3-0.4 s and about 75 MB once per process; a no-op without Triton or once it is imported.
    """
    if "triton" in sys.modules:
        return
    try:
        import triton  # noqa: F401 - loading libtriton.so before Mesa's LLVM is the point
    except Exception:  # noqa: BLE001 - a Triton that cannot import cannot crash a later import either
        pass


def gl_renderer(model, height: int, width: int, *, triton_first: bool = True):  # noqa: ANN001, ANN201 - mujoco types
    """A ``mujoco.Renderer`` for ``model`` at ``height`` x ``width``: the one place a GL context is made.

    Use it instead of ``mujoco.Renderer``. It imports Triton first (see the module docstring);
    ``triton_first=False`` is for the render process only, which imports nothing after its context.
    """
    import mujoco

    if triton_first:
        _load_triton_first()
    return mujoco.Renderer(model, height, width)


def _configure_scene(renderer) -> None:
    import mujoco

    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX):
        renderer.scene.flags[flag] = False


class InlineRenderer:
    """Renders the given model's cameras in the calling process (the render process uses this too).

    ``triton_first``: see ``gl_renderer``; leave it on anywhere but in the render process.
    """

    def __init__(self, xml: str, cameras: tuple[str, ...], height: int, width: int, *, triton_first: bool = True) -> None:
        import mujoco

        self._mujoco = mujoco
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.cameras = cameras
        self.renderer = gl_renderer(self.model, height, width, triton_first=triton_first)
        _configure_scene(self.renderer)

    def render(self, qpos: np.ndarray) -> dict[str, np.ndarray]:
        """Images (uint8 HxWx3) of every camera for joint positions ``qpos``."""
        mj = self._mujoco
        self.data.qpos[:] = qpos
        mj.mj_kinematics(self.model, self.data)
        mj.mj_camlight(self.model, self.data)
        out = {}
        for cam in self.cameras:
            self.renderer.update_scene(self.data, cam)
            _configure_scene(self.renderer)
            out[cam] = self.renderer.render().copy()
        return out

    def close(self) -> None:
        """Free the GL context."""
        self.renderer.close()


_VERSION = 0  # output header slot: seqlock version (odd while the render process writes)
_OUT_SEQ = 1  # output header slot: request number the frames show
_OUT_T = 2  # output header slot: sim time the frames show
_OUT_HEADER = 3


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach to a segment the parent owns, without this process's resource tracker unlinking it at exit."""
    from multiprocessing import resource_tracker

    shm = shared_memory.SharedMemory(name=name)
    try:
        resource_tracker.unregister(shm._name, "shared_memory")  # Python < 3.13 has no track=False
    except Exception:  # noqa: BLE001 - best effort, the parent unlinks anyway
        pass
    return shm


def _child_main(argv: list[str]) -> int:
    """Entry point of the render process: ``python -m rac_core.sim.renderer XML REQ OUT CAMS H W NQ``."""
    import select

    xml_path, req_name, out_name, cams, height, width, nq = argv
    cameras = tuple(cams.split(","))
    height, width, nq = int(height), int(width), int(nq)
    with open(xml_path) as f:
        xml = f.read()
    req = _attach(req_name)
    out = _attach(out_name)
    req_arr = np.ndarray((_HEADER + nq,), dtype=np.float64, buffer=req.buf)
    hdr = np.ndarray((_OUT_HEADER,), dtype=np.float64, buffer=out.buf)
    frames = np.ndarray((len(cameras), height, width, 3), dtype=np.uint8, buffer=out.buf, offset=8 * _OUT_HEADER)
    # All of this process's imports are above and it imports nothing later: no Triton to load first.
    inline = InlineRenderer(xml, cameras, height, width, triton_first=False)
    print("ready", flush=True)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # nobody reads stdout any more: never block on it
    stdin = sys.stdin.fileno()
    last = -1.0
    try:
        while True:
            r, _, _ = select.select([stdin], [], [], 0.05)
            if r:
                chunk = os.read(stdin, 4096)
                if not chunk:  # parent closed the pipe: shut down
                    break
            while True:  # seqlock read of the newest request
                s1 = req_arr[0]
                t_sim = float(req_arr[1])
                qpos = req_arr[_HEADER:].copy()
                if req_arr[0] == s1 and s1 >= 0:
                    break
                if s1 < 0:
                    time.sleep(0.0002)
            if s1 == last:
                continue
            images = inline.render(qpos)
            hdr[_VERSION] += 1
            for i, cam in enumerate(cameras):
                frames[i] = images[cam]
            hdr[_OUT_SEQ], hdr[_OUT_T] = s1, t_sim
            hdr[_VERSION] += 1
            last = s1
    finally:
        inline.close()
        del req_arr, hdr, frames
        req.close()
        out.close()
    return 0


class RenderProcess:
    """A child process rendering ``cameras`` of the scene ``xml`` at ``height`` x ``width``.

    It is started as ``python -m rac_core.sim.renderer`` (so it never re-imports the caller's
    script). Requests and frames live in two shared-memory segments guarded by sequence locks;
    a pipe to the child's stdin only wakes it up, and closing it asks the child to exit.

    Ending the child never depends on it cooperating: ``close()`` (and a ``start()`` that fails)
    escalates to SIGTERM and then SIGKILL after the grace periods below, reaps the child, and
    always unlinks both segments and the scene file.
    """

    EXIT_GRACE_S = 5.0  # s the child gets to exit by itself once its stdin is closed
    TERM_GRACE_S = 2.0  # s it gets after SIGTERM before SIGKILL
    # s to wait for it to end after SIGKILL before giving up on reaping it: tearing down a killed
    # render process took over 5 s on a loaded machine, so this only bounds a child stuck in the kernel
    KILL_WAIT_S = 30.0

    def __init__(self, xml: str, cameras: tuple[str, ...], height: int, width: int, nq: int) -> None:
        self.xml = xml
        self.cameras = tuple(cameras)
        self.height = height
        self.width = width
        self.nq = nq
        self._proc: subprocess.Popen | None = None
        self._seq = 0
        self._req = self._out = None
        self._last: tuple[dict[str, np.ndarray], float, int] = ({}, float("nan"), -1)

    @property
    def running(self) -> bool:
        """True while the render process is alive."""
        return self._proc is not None and self._proc.poll() is None

    def _child_command(self, args: list[str]) -> list[str]:
        """The command line of the render process for its arguments ``args``."""
        return [sys.executable, "-m", "rac_core.sim.renderer", *args]

    def start(self, timeout: float = 60.0) -> None:
        """Start the process and wait until its GL context is ready.

        Raises ``RenderError`` when it exits or is not ready within ``timeout`` seconds; the child
        is then ended and the shared memory freed, as by ``close()``.
        """
        if self._proc is not None or self._req is not None:
            raise RenderError("render process already started: close() it first")
        try:
            self._spawn()
            why = self._await_ready(timeout)
        except OSError as e:  # no shared memory, no temp file or no interpreter to run
            self._release(graceful=False)
            raise RenderError(f"render process failed to start: {e}") from e
        except BaseException:
            self._release(graceful=False)
            raise
        if why is not None:
            self._stderr.seek(0)
            tail = self._stderr.read().decode(errors="replace").strip().splitlines()[-3:]
            self._release(graceful=False)
            raise RenderError(f"render process failed to start: {' | '.join([why, *tail])}", timeout_s=timeout)

    def _spawn(self) -> None:
        n_img = len(self.cameras) * self.height * self.width * 3
        self._req = shared_memory.SharedMemory(create=True, size=8 * (_HEADER + self.nq))
        self._out = shared_memory.SharedMemory(create=True, size=8 * _OUT_HEADER + n_img)
        self._req_arr = np.ndarray((_HEADER + self.nq,), dtype=np.float64, buffer=self._req.buf)
        self._req_arr[:] = 0.0
        self._req_arr[0] = -1.0
        self._hdr = np.ndarray((_OUT_HEADER,), dtype=np.float64, buffer=self._out.buf)
        self._hdr[:] = (0.0, -1.0, np.nan)
        self._frames = np.ndarray(
            (len(self.cameras), self.height, self.width, 3), dtype=np.uint8, buffer=self._out.buf,
            offset=8 * _OUT_HEADER,
        )
        fd, self._xml_path = tempfile.mkstemp(suffix=".xml", prefix="rac_render_")
        with os.fdopen(fd, "w") as f:
            f.write(self.xml)
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"])
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        args = [self._xml_path, self._req.name, self._out.name, ",".join(self.cameras),
                str(self.height), str(self.width), str(self.nq)]
        self._stderr = tempfile.TemporaryFile()
        self._proc = subprocess.Popen(
            self._child_command(args),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, env=env,
        )
        os.set_blocking(self._proc.stdin.fileno(), False)

    def _await_ready(self, timeout: float) -> str | None:
        """Wait for the child's ``ready`` line; None once it came, else why it did not."""
        import select

        fd = self._proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        said = b""
        while b"\n" not in said:  # os.read, not readline: a partial line must not block past the deadline
            left = deadline - time.monotonic()
            if left <= 0:
                return f"not ready after {timeout:g} s"
            r, _, _ = select.select([fd], [], [], left)
            if not r:
                continue
            chunk = os.read(fd, 256)
            if not chunk:
                code = self._proc.poll()
                return "closed its output before it was ready" + (f" (exit code {code})" if code is not None else "")
            said += chunk
        line = said.split(b"\n", 1)[0].strip()
        return None if line == b"ready" else f"said {line[:80]!r} instead of b'ready'"

    def submit(self, qpos: np.ndarray, t_sim: float) -> int:
        """Ask for frames of joint positions ``qpos`` at sim time ``t_sim``; returns the request number."""
        if not self.running:
            raise RenderError("render process is not running")
        self._seq += 1
        self._req_arr[0] = -1.0  # writing
        self._req_arr[_HEADER:] = qpos
        self._req_arr[1] = t_sim
        self._req_arr[0] = self._seq
        try:
            os.write(self._proc.stdin.fileno(), b"w")
        except BlockingIOError:  # the child has unread wake-ups already
            pass
        return self._seq

    def latest(self) -> tuple[dict[str, np.ndarray], float, int]:
        """Copies of the newest frames, the sim time they show and their request number (-1: none yet)."""
        for _ in range(50):
            v1 = self._hdr[_VERSION]
            if int(v1) % 2 == 0:
                frames = self._frames.copy()
                seq, t_sim = int(self._hdr[_OUT_SEQ]), float(self._hdr[_OUT_T])
                if self._hdr[_VERSION] == v1:
                    self._last = ({cam: frames[i] for i, cam in enumerate(self.cameras)}, t_sim, seq)
                    break
            time.sleep(0.0001)
        # After 50 torn reads in a row, the previous consistent copy is returned.
        return self._last

    def wait_for(self, seq: int, timeout: float = 30.0) -> tuple[dict[str, np.ndarray], float, int]:
        """Block until request ``seq`` (or a newer one) is rendered, then return ``latest()``."""
        deadline = time.monotonic() + timeout
        while True:
            out = self.latest()
            if out[2] >= seq:
                return out
            if not self.running:
                raise RenderError("render process died")
            if time.monotonic() > deadline:
                raise RenderError(f"frame {seq} not rendered within {timeout} s")
            time.sleep(0.0005)

    def close(self) -> None:
        """Stop the process and free the shared memory; safe to call twice, never raises for the child.

        The child gets ``EXIT_GRACE_S`` to exit once its stdin is closed, then SIGTERM, then SIGKILL
        after ``TERM_GRACE_S``; one that had to be signalled is logged in one line.
        """
        self._release(graceful=True)

    def _release(self, graceful: bool) -> None:
        """End the child (asking first when ``graceful``), then free the scene file and shared memory."""
        try:
            if self._proc is not None:
                proc, self._proc = self._proc, None
                try:
                    _end_child(proc, self.EXIT_GRACE_S if graceful else 0.0, self.TERM_GRACE_S, self.KILL_WAIT_S)
                finally:
                    proc.stdout.close()
        finally:
            stderr, self._stderr = getattr(self, "_stderr", None), None
            if stderr is not None:
                stderr.close()
            path, self._xml_path = getattr(self, "_xml_path", None), None
            if path:
                try:
                    os.unlink(path)
                except FileNotFoundError:
                    pass
            for attr in ("_req_arr", "_hdr", "_frames"):
                if hasattr(self, attr):
                    delattr(self, attr)
            for attr in ("_req", "_out"):
                shm = getattr(self, attr, None)
                setattr(self, attr, None)
                if shm is not None:
                    try:
                        shm.unlink()  # first: the name goes even if unmapping fails
                    except FileNotFoundError:
                        pass
                    shm.close()


def _end_child(proc: subprocess.Popen, exit_s: float, term_s: float, kill_s: float) -> None:
    """Close ``proc``'s stdin, give it ``exit_s`` to exit, then SIGTERM, SIGKILL after ``term_s``, and reap it.

    Never raises for a child that will not stop: one that outlives SIGKILL by ``kill_s`` (stuck in
    the kernel) is logged and left to the interpreter to reap later.
    """
    try:
        proc.stdin.close()
    except OSError:  # the child is gone and the pipe broken: nothing to ask
        pass
    try:
        proc.wait(exit_s)
        return
    except subprocess.TimeoutExpired:
        pass
    proc.terminate()
    try:
        proc.wait(term_s)
        log.warning("render process %d did not exit within %g s of closing its input; SIGTERM ended it",
                    proc.pid, exit_s)
        return
    except subprocess.TimeoutExpired:
        pass
    proc.kill()
    try:
        proc.wait(kill_s)
        log.warning("render process %d outlived its input closing (%g s) and SIGTERM (%g s); SIGKILL ended it",
                    proc.pid, exit_s, term_s)
    except subprocess.TimeoutExpired:
        log.warning("render process %d still runs %g s after SIGKILL; left unreaped", proc.pid, kill_s)


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
