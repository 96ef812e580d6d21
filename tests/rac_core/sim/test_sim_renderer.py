"""Cameras: a separate render process with shared memory; frames carry the sim time they show."""

from __future__ import annotations

import importlib.util
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rac_core.sim.env import SimBackend, SimConfig
from rac_core.sim.expert import ScriptedExpert
from rac_core.sim.renderer import InlineRenderer, RenderError, RenderProcess
from rac_core.sim.scene import CAMERAS
from tests.waiting import wait_until

os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(scope="module")
def cam_backend() -> SimBackend:
    b = SimBackend(SimConfig(cameras=CAMERAS, image_size=(96, 128)))
    b.connect()
    yield b
    b.close()


def test_reset_returns_frames_of_the_new_episode(cam_backend: SimBackend) -> None:
    obs = cam_backend.reset(0)
    assert set(obs.images) == set(CAMERAS)
    for cam in CAMERAS:
        img = obs.images[cam]
        assert img.shape == (96, 128, 3) and img.dtype == np.uint8
        assert obs.image_times[cam] == 0.0
        assert img.std() > 5  # not a blank frame
    assert cam_backend.observation_spec.cameras["overhead"] == (96, 128, 3)


def test_frames_lag_at_most_and_catch_up_with_the_state(cam_backend: SimBackend) -> None:
    obs = cam_backend.reset(1)
    expert = ScriptedExpert(cam_backend, seed=1)
    for _ in range(30):
        cam_backend.act(expert.act(obs))
        obs = cam_backend.observe()
        for cam in CAMERAS:
            assert obs.image_times[cam] <= obs.t_sim
    # Control does not wait for rendering; once rendering catches up the frame shows the current time.
    seq = cam_backend._renderer.submit(cam_backend.physics.data.qpos, cam_backend.physics.time)
    images, t_img, _ = cam_backend._renderer.wait_for(seq)
    assert t_img == pytest.approx(cam_backend.physics.time)


def test_process_frames_equal_inline_rendering(cam_backend: SimBackend) -> None:
    cam_backend.reset(2)
    a = cam_backend.current_action()
    a[0] += 0.08
    for _ in range(40):
        cam_backend.act(a)
    seq = cam_backend._renderer.submit(cam_backend.physics.data.qpos, cam_backend.physics.time)
    images, _, _ = cam_backend._renderer.wait_for(seq)
    inline = InlineRenderer(cam_backend.physics.xml, CAMERAS, 96, 128)
    ref = inline.render(cam_backend.physics.data.qpos.copy())
    inline.close()
    for cam in CAMERAS:
        assert np.abs(images[cam].astype(int) - ref[cam].astype(int)).mean() < 1.0


def test_projected_block_centre_lands_on_white_pixels(cam_backend: SimBackend) -> None:
    obs = cam_backend.reset(0)
    p, _ = cam_backend.physics.object_pose("white_block")
    top = p + np.array([0.0, 0.0, 0.04])
    k = cam_backend.camera_intrinsics("overhead")
    assert (k.width, k.height) == (128, 96)
    u, v = np.round(cam_backend.project(top[None], "overhead")[0]).astype(int)
    pix = obs.images["overhead"][v, u].astype(int)
    assert pix.min() > 180, pix  # the white block's top face
    # And the blue socket is blue where it projects.
    s, _ = cam_backend.physics.object_pose("blue_socket")
    u, v = np.round(cam_backend.project((s + [0.0, 0.03, 0.05])[None], "overhead")[0]).astype(int)
    r, g, b = obs.images["overhead"][v, u].astype(int)
    assert b > r + 60 and b > g + 30


def test_close_stops_the_render_process() -> None:
    b = SimBackend(SimConfig(cameras=("overhead",), image_size=(32, 32)))
    b.connect()
    proc = b._renderer._proc
    assert proc.poll() is None
    b.reset(0)
    b.close()
    assert proc.poll() is not None
    assert not b.is_connected
    b.close()  # twice is fine


def test_torch_imports_after_rendering_in_the_same_process() -> None:
    """EGL first, then torchvision (-> torch._dynamo -> triton): the order that crashed on llvmpipe.

    Mesa's first EGL context loads the system libLLVM; a Triton imported afterwards used to die in
    its static initializers (a segmentation fault). It runs in a child so a crash fails this test
    instead of the suite.
    """
    if importlib.util.find_spec("triton") is None:
        pytest.skip("triton is not installed: nothing to crash")
    later = [m for m in ("torchvision", "triton") if importlib.util.find_spec(m) is not None]
    code = textwrap.dedent(f"""
        import numpy as np
        from rac_core.sim.env import SimBackend, SimConfig
        from rac_core.sim.renderer import InlineRenderer
        from rac_core.sim.scene import CAMERAS

        backend = SimBackend(SimConfig())
        backend.connect()
        backend.reset(0)
        qpos = backend.physics.data.qpos.copy()
        inline = InlineRenderer(backend.physics.xml, CAMERAS, 48, 64)
        before = inline.render(qpos)
        for name in {later!r}:
            __import__(name)
        after = inline.render(qpos)
        inline.close()
        for cam in CAMERAS:
            assert before[cam].std() > 5 and np.array_equal(before[cam], after[cam]), cam
        print("ok")
    """)
    root = str(Path(__file__).resolve().parents[3])
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, f"exit {proc.returncode}: {proc.stderr[-2000:]}"
    assert proc.stdout.strip().endswith("ok")


# --- ending a render process that does not cooperate ----------------------------------------------
# A child stuck in its GL start-up or wedged mid-render ignores its closed stdin; these stand-ins do
# the same on purpose (and ignore SIGTERM too) so that only SIGKILL can end them.

_STUBBORN = textwrap.dedent("""
    import pathlib, signal, sys
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    pathlib.Path(sys.argv[1]).touch()  # SIGTERM is ignored from here on
    if sys.argv[2] == "ready":
        print("ready", flush=True)
    while True:  # never reads stdin, so a closed pipe does not end it either; only SIGKILL does
        signal.pause()
""")

_RENDERER_LOG = "rac_core.sim.renderer"


class _StandIn(RenderProcess):
    """A RenderProcess whose child is ``_STUBBORN``; it keeps what a test needs to check after close()."""

    EXIT_GRACE_S = 0.2
    TERM_GRACE_S = 0.2

    def __init__(self, marker: Path, say_ready: bool) -> None:
        super().__init__("<mujoco/>", ("cam",), 4, 4, 3)
        self.marker = marker
        self.say_ready = say_ready

    def _child_command(self, args: list[str]) -> list[str]:
        xml_path, req_name, out_name = args[:3]
        self.leftovers = [Path("/dev/shm", req_name), Path("/dev/shm", out_name), Path(xml_path)]
        return [sys.executable, "-c", _STUBBORN, str(self.marker), "ready" if self.say_ready else "silent"]

    def _spawn(self) -> None:
        super()._spawn()
        self.child = self._proc

    def _await_ready(self, timeout: float) -> str | None:
        # Without this the deadline could pass before the child ignores SIGTERM on a loaded machine,
        # and SIGTERM alone would end it: the test would not reach the SIGKILL it is about.
        wait_until(self.marker.exists, timeout=60.0, what="the stand-in child to ignore SIGTERM")
        return super()._await_ready(timeout)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _assert_ended_and_freed(proc: subprocess.Popen, leftovers: list[Path]) -> None:
    assert proc.returncode == -signal.SIGKILL, proc.returncode  # reaped by close(), and it took SIGKILL
    assert not _pid_alive(proc.pid)
    assert [p for p in leftovers if p.exists()] == []  # both shared-memory segments and the scene file


def test_close_kills_a_render_process_that_ignores_its_input_and_sigterm(tmp_path: Path, caplog) -> None:
    rp = _StandIn(tmp_path / "ignoring", say_ready=True)
    rp.start(timeout=60.0)
    assert rp.running and all(p.exists() for p in rp.leftovers)
    with caplog.at_level(logging.WARNING, logger=_RENDERER_LOG):
        rp.close()  # returns: no TimeoutExpired
    _assert_ended_and_freed(rp.child, rp.leftovers)
    warnings = [r for r in caplog.records if r.name == _RENDERER_LOG]
    assert len(warnings) == 1 and "SIGKILL ended it" in warnings[0].getMessage()
    assert not rp.running
    rp.close()  # twice is fine


def test_a_start_that_times_out_kills_the_child_frees_the_memory_and_raises_render_error(tmp_path: Path) -> None:
    rp = _StandIn(tmp_path / "ignoring", say_ready=False)
    with pytest.raises(RenderError, match=r"failed to start: not ready after 0\.5 s"):
        rp.start(timeout=0.5)
    _assert_ended_and_freed(rp.child, rp.leftovers)
    assert not rp.running
    rp.close()  # nothing left to do, and no error


def test_a_child_that_cannot_be_run_raises_render_error_and_frees_the_memory(tmp_path: Path) -> None:
    class NoInterpreter(_StandIn):
        def _child_command(self, args: list[str]) -> list[str]:
            super()._child_command(args)
            return [str(tmp_path / "no-such-python")]

    rp = NoInterpreter(tmp_path / "unused", say_ready=True)
    with pytest.raises(RenderError, match="failed to start: .*no-such-python"):
        rp.start(timeout=5.0)
    assert [p for p in rp.leftovers if p.exists()] == []
    assert not rp.running


def test_close_kills_a_real_render_process_stopped_with_sigstop() -> None:
    """A frozen render process (SIGSTOP: closed stdin and SIGTERM both wait for it) still ends."""
    xml = '<mujoco><worldbody><camera name="c" pos="0 0 1"/><geom type="sphere" size="0.1"/></worldbody></mujoco>'
    rp = RenderProcess(xml, ("c",), 16, 16, 0)
    rp.EXIT_GRACE_S = rp.TERM_GRACE_S = 0.2
    rp.start(timeout=120.0)
    images, _, _ = rp.wait_for(rp.submit(np.zeros(0), 0.0))
    assert images["c"].shape == (16, 16, 3)
    proc = rp._proc
    leftovers = [Path("/dev/shm", rp._req.name), Path("/dev/shm", rp._out.name), Path(rp._xml_path)]
    os.kill(proc.pid, signal.SIGSTOP)
    rp.close()
    _assert_ended_and_freed(proc, leftovers)
