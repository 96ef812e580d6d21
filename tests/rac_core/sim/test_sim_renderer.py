"""Cameras: a separate render process with shared memory; frames carry the sim time they show."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rac_core.sim.env import SimBackend, SimConfig
from rac_core.sim.expert import ScriptedExpert
from rac_core.sim.renderer import InlineRenderer
from rac_core.sim.scene import CAMERAS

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
