"""Gripper trackers: pinhole projection maths, the MuJoCo camera adapter, and SAM2 end to end."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from rac_core.errors import InvalidInput, NotFound
from rac_core.sim.renderer import gl_renderer
from rac_core.tracking import (
    CheckpointNotFound,
    InvalidCheckpoint,
    GripperPrompt,
    GripperTracks,
    InvalidCamera,
    InvalidFrames,
    InvalidPrompt,
    PinholeCamera,
    ProjectionTracker,
    Sam2Tracker,
    UnknownSam2Config,
    UnsupportedCamera,
    camera_from_backend,
    camera_from_mujoco,
    gripper_world_from_sites,
    intrinsic_matrix,
    mask_centroid,
    project_points,
    prompt_from_projection,
    prompts_from_projection,
)

SAM2_CHECKPOINT_ENV = "RAC_SAM2_CHECKPOINT"


def overhead_camera(width: int = 128, height: int = 96, f: float = 100.0, z: float = 1.0) -> PinholeCamera:
    """A camera ``z`` metres above the origin looking straight down; image u along +x, v along -y."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, z]
    return PinholeCamera(fx=f, fy=f, cx=(width - 1) / 2, cy=(height - 1) / 2, width=width, height=height, T_cam_world=T)


# ---------------------------------------------------------------------------------------------
# projection maths
# ---------------------------------------------------------------------------------------------


def test_project_points_identity_pose_hand_computed():
    K = intrinsic_matrix(100.0, 200.0, 10.0, 20.0)
    uv = project_points(K, np.eye(4), np.array([[1.0, 2.0, 4.0], [0.0, 0.0, 2.0]]))
    # u = 100 * 1/4 + 10, v = 200 * 2/4 + 20; a point on the optical axis lands on the principal point
    np.testing.assert_allclose(uv, [[35.0, 120.0], [10.0, 20.0]])


def test_project_points_overhead_camera_hand_computed():
    cam = overhead_camera()
    # (X, Y, 0) is 1 m in front: u = 100 X + 63.5, v = -100 Y + 47.5
    uv = cam.project(np.array([[0.1, 0.2, 0.0], [-0.3, -0.1, 0.0], [0.1, 0.2, 0.5]]))
    np.testing.assert_allclose(uv[0], [73.5, 27.5])
    np.testing.assert_allclose(uv[1], [33.5, 57.5])
    # half as far away: twice the offset from the principal point
    np.testing.assert_allclose(uv[2], [83.5, 7.5])


def test_project_points_keeps_batch_shape_and_blanks_points_behind():
    cam = overhead_camera()
    pts = np.zeros((5, 2, 3))
    pts[..., 2] = 0.0
    pts[3, 1, 2] = 1.0  # at the camera centre
    pts[4, 0, 2] = 2.0  # above (behind) the camera
    uv = cam.project(pts)
    assert uv.shape == (5, 2, 2)
    assert np.isnan(uv[3, 1]).all() and np.isnan(uv[4, 0]).all()
    np.testing.assert_allclose(uv[0, 0], [63.5, 47.5])


def test_project_points_agrees_with_opencv_on_random_poses():
    rng = np.random.default_rng(3)
    for _ in range(20):
        rvec = rng.normal(size=3)
        R, _ = cv2.Rodrigues(rvec)
        t = rng.normal(size=3) + [0.0, 0.0, 5.0]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        K = intrinsic_matrix(*rng.uniform([50, 50, 10, 10], [500, 500, 300, 200]))
        pts = rng.normal(size=(30, 3))
        ours = project_points(K, T, pts)
        theirs, _ = cv2.projectPoints(pts, rvec, t, K, None)
        ahead = (pts @ R.T + t)[:, 2] > 0
        np.testing.assert_allclose(ours[ahead], theirs[:, 0][ahead], rtol=1e-9, atol=1e-7)
        assert np.isnan(ours[~ahead]).all()


def test_camera_refuses_bad_parameters():
    with pytest.raises(InvalidCamera):
        PinholeCamera(fx=0.0, fy=1.0, cx=0, cy=0, width=4, height=4, T_cam_world=np.eye(4))
    skewed = np.eye(4)
    skewed[0, 1] = 0.5
    with pytest.raises(InvalidCamera):
        PinholeCamera(fx=1.0, fy=1.0, cx=0, cy=0, width=4, height=4, T_cam_world=skewed)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(InvalidCamera):
        PinholeCamera(fx=1.0, fy=1.0, cx=0, cy=0, width=4, height=4, T_cam_world=mirrored)
    with pytest.raises(InvalidInput):
        project_points(np.eye(3), np.eye(4), np.zeros((4, 2)))


def test_projection_tracker_respects_stride_and_flags_grippers_off_image():
    cam = overhead_camera()
    n = 10
    left = np.zeros((n, 3))
    left[:, 0] = np.linspace(-1.0, 1.0, n)  # starts off the left edge, ends off the right one
    right = np.tile([0.2, -0.1, 0.0], (n, 1))
    tracker = ProjectionTracker(cam, {"left": left, "right": right}, stride=3)
    calls = []
    tracks = tracker.track(None, progress=lambda done, total: calls.append((done, total)))
    np.testing.assert_array_equal(tracks.frame_indices, [0, 3, 6, 9])
    assert tracks.grippers == ("left", "right")
    assert tracks.positions.shape == (4, 2, 2) and tracks.valid.shape == (4, 2)
    expected_u = 100 * left[[0, 3, 6, 9], 0] + 63.5
    assert tracks.valid[:, 0].tolist() == [bool(-0.5 <= u <= 127.5) for u in expected_u]
    assert tracks.valid[:, 0].tolist() == [False, True, True, False]
    assert np.isnan(tracks.positions[[0, 3], 0]).all()
    np.testing.assert_allclose(tracks.positions[tracks.valid[:, 0], 0, 0], expected_u[tracks.valid[:, 0]])
    np.testing.assert_allclose(tracks.positions[:, 1], np.tile([83.5, 57.5], (4, 1)))
    assert tracks.valid[:, 1].all()
    assert calls[-1] == (4, 4)


def test_projection_tracker_checks_its_inputs():
    cam = overhead_camera()
    traj = np.zeros((4, 3))
    tracker = ProjectionTracker(cam, {"left": traj})
    with pytest.raises(InvalidFrames):
        tracker.track([np.zeros((96, 128, 3), np.uint8)] * 3)  # 3 frames, 4 positions
    with pytest.raises(InvalidFrames):
        tracker.track([np.zeros((64, 64, 3), np.uint8)] * 4)  # not the camera's size
    with pytest.raises(InvalidPrompt):
        tracker.track(None, {"right": GripperPrompt(point=(1, 1))})
    with pytest.raises(InvalidInput):
        ProjectionTracker(cam, {"left": np.full((4, 3), np.nan)})
    with pytest.raises(InvalidInput):
        ProjectionTracker(cam, {"left": traj, "right": np.zeros((5, 3))})
    with pytest.raises(InvalidInput):
        ProjectionTracker(cam, {"left": traj}, stride=0)
    only_left = tracker.track([np.zeros((96, 128, 3), np.uint8)] * 4, {"left": GripperPrompt(point=(1, 1))})
    assert only_left.grippers == ("left",) and len(only_left) == 4


def test_prompt_from_projection_points_at_the_gripper_and_boxes_it():
    cam = overhead_camera()
    p = np.array([0.1, 0.2, 0.0])
    prompt = prompt_from_projection(cam, p, box_radius_m=0.05)
    assert prompt.point == pytest.approx((73.5, 27.5))
    u0, v0, u1, v1 = prompt.box
    assert u0 < 73.5 < u1 and v0 < 27.5 < v1
    # the top of the cube is nearer the camera, so the box is wider than 2 * 5 px
    assert u1 - u0 > 10.0
    with pytest.raises(InvalidPrompt):
        prompt_from_projection(cam, np.array([5.0, 0.0, 0.0]))  # off the image
    prompts = prompts_from_projection(cam, {"left": np.array([[0.0, 0.0, 0.0], [9.0, 9.0, 9.0]])})
    assert prompts["left"].point == pytest.approx((63.5, 47.5)) and prompts["left"].box is None


def test_gripper_prompt_validation():
    with pytest.raises(InvalidPrompt):
        GripperPrompt()
    with pytest.raises(InvalidPrompt):
        GripperPrompt(box=(10, 10, 5, 20))
    with pytest.raises(InvalidPrompt):
        GripperPrompt(point=(float("nan"), 1.0))
    with pytest.raises(InvalidPrompt):
        GripperPrompt(point=(200.0, 10.0)).check_inside(128, 96, "left")


# ---------------------------------------------------------------------------------------------
# MuJoCo camera adapter against a real render
# ---------------------------------------------------------------------------------------------

MJCF = """
<mujoco>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true" castshadow="false"/>
    <geom type="plane" size="2 2 0.01" rgba="0.3 0.3 0.3 1"/>
    <camera name="overhead" pos="0.1 -0.5 1.0" xyaxes="1 0 0 0 0.8 0.6" fovy="60"/>
    <camera name="ortho" pos="0 0 1" projection="orthographic" fovy="1"/>
    <body name="left" mocap="true" pos="-0.2 0.1 0.05">
      <geom type="sphere" size="0.025" rgba="1 0 0 1" contype="0" conaffinity="0"/><site name="left_site"/>
    </body>
    <body name="right" mocap="true" pos="0.25 0.2 0.1">
      <geom type="sphere" size="0.025" rgba="0 1 0 1" contype="0" conaffinity="0"/><site name="right_site"/>
    </body>
  </worldbody>
</mujoco>
"""


def silhouette_centroid(mujoco, model, seg: np.ndarray, body: str) -> np.ndarray:
    """Centroid (u, v) of a body's first geom in a segmentation render (exact silhouette, no shading)."""
    geom = model.body_geomadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)]
    mask = (seg[..., 0] == geom) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    vs, us = np.nonzero(mask)
    assert len(us) > 5, f"{body} is not visible in the render"
    return np.array([us.mean(), vs.mean()])


@pytest.fixture(scope="module")
def mujoco_scene():
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_string(MJCF)
    data = mujoco.MjData(model)
    renderer = gl_renderer(model, 240, 320)
    yield mujoco, model, data, renderer
    renderer.close()


def test_projected_gripper_site_lands_on_the_gripper_in_a_mujoco_render(mujoco_scene):
    mujoco, model, data, renderer = mujoco_scene
    mujoco.mj_forward(model, data)
    cam = camera_from_mujoco(model, data, "overhead", 320, 240)
    rng = np.random.default_rng(0)
    renderer.enable_segmentation_rendering()
    try:
        for _ in range(6):
            data.mocap_pos[0] = [rng.uniform(-0.4, 0.4), rng.uniform(-0.1, 0.4), rng.uniform(0.03, 0.2)]
            data.mocap_pos[1] = [rng.uniform(-0.4, 0.4), rng.uniform(-0.1, 0.4), rng.uniform(0.03, 0.2)]
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, "overhead")
            seg = renderer.render()
            for body in ("left", "right"):
                uv = cam.project(data.site(f"{body}_site").xpos)
                assert cam.in_image(uv)
                # a small sphere's silhouette is centred on its projected centre (a half-pixel slip in
                # the principal point or a flipped axis would show here)
                assert np.linalg.norm(uv - silhouette_centroid(mujoco, model, seg, body)) < 0.35, body
    finally:
        renderer.disable_segmentation_rendering()

    # and on the colour image the gripper is where the projection says
    renderer.update_scene(data, "overhead")
    rgb = renderer.render()
    u, v = np.rint(cam.project(data.site("left_site").xpos)).astype(int)
    r, g, b = (int(x) for x in rgb[v, u])
    assert r > 2 * max(g, b), (r, g, b)


def test_mujoco_adapter_refuses_cameras_it_does_not_model(mujoco_scene):
    mujoco, model, data, _ = mujoco_scene
    fresh = mujoco.MjData(model)
    with pytest.raises(InvalidInput, match="mj_forward"):
        camera_from_mujoco(model, fresh, "overhead", 64, 64)
    with pytest.raises(UnsupportedCamera):
        camera_from_mujoco(model, data, "ortho", 64, 64)
    with pytest.raises(InvalidInput):
        camera_from_mujoco(model, data, "no_such_camera", 64, 64)


def test_projected_tcp_lands_between_the_fingers_in_the_simulators_overhead_view(mujoco_scene):
    mujoco = mujoco_scene[0]
    from rac_core.sim.env import SimBackend, SimConfig

    backend = SimBackend(SimConfig(image_size=(224, 224)))
    backend.connect()
    renderer = gl_renderer(backend.physics.model, 224, 224)
    renderer.enable_segmentation_rendering()
    hide_sites = mujoco.MjvOption()
    hide_sites.sitegroup[:] = 0  # the TCP marker sites would otherwise be what the pixel shows
    model = backend.physics.model
    try:
        backend.reset(seed=3)
        offsets = [np.zeros(3), np.array([0.06, 0.05, -0.08]), np.array([-0.05, -0.04, 0.05])]
        for offset in offsets:
            action = backend.current_action().copy()
            action[0:3] += offset
            action[7:10] += offset * [1.0, -1.0, 1.0]
            for _ in range(40):
                backend.act(action)
            cam = camera_from_backend(backend, "overhead")
            # the simulator's own camera model and the MuJoCo adapter agree
            ours = camera_from_mujoco(model, backend.physics.data, "overhead", 224, 224)
            np.testing.assert_allclose(ours.K, cam.K, atol=1e-9)
            np.testing.assert_allclose(ours.T_cam_world, cam.T_cam_world, atol=1e-9)
            sites = backend.gripper_sites()
            tracks = ProjectionTracker(cam, gripper_world_from_sites(sites[None])).track(None)
            np.testing.assert_allclose(tracks.positions[0], backend.project(sites, "overhead"), atol=1e-9)
            renderer.update_scene(backend.physics.data, "overhead", scene_option=hide_sites)
            seg = renderer.render()
            for g, arm in enumerate(tracks.grippers):
                bodies = [model.body(f"{arm}_{b}").id for b in ("gripper", "finger_a", "finger_b")]
                geoms = [i for i in range(model.ngeom) if int(model.geom_bodyid[i]) in bodies]
                vs, us = np.nonzero((seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], geoms))
                assert len(us) > 10, f"{arm} gripper not visible"
                u, v = tracks.positions[0, g]
                assert tracks.valid[0, g]
                # the tool centre point sits between the fingers: inside the gripper's silhouette box
                assert us.min() <= u <= us.max() and vs.min() <= v <= vs.max(), (arm, (u, v), offset)
    finally:
        renderer.close()
        backend.close()


# ---------------------------------------------------------------------------------------------
# SAM2
# ---------------------------------------------------------------------------------------------


def test_mask_centroid():
    mask = np.zeros((20, 30), bool)
    mask[4:7, 10:14] = True  # rows 4..6, cols 10..13
    (u, v), ok = mask_centroid(mask)
    assert ok and (u, v) == pytest.approx((11.5, 5.0))
    (u, v), ok = mask_centroid(np.zeros((20, 30), bool))
    assert not ok and np.isnan(u) and np.isnan(v)
    assert not mask_centroid(mask, min_area_px=13)[1]  # 12 pixels are too few
    assert not mask_centroid(np.ones((20, 30), bool), max_area_fraction=0.5)[1]  # the whole image is no gripper


def synthetic_frames(n: int, height: int = 96, width: int = 128) -> tuple[list[np.ndarray], np.ndarray]:
    """Two coloured discs moving over a grey table; returns frames and the discs' centres (N, 2, 2)."""
    frames, centres = [], np.zeros((n, 2, 2))
    for i in range(n):
        img = np.full((height, width, 3), 90, np.uint8)
        left = (int(30 + 4 * i), 40)
        right = (100, int(70 - 3 * i))
        cv2.circle(img, left, 7, (230, 40, 40), -1)
        cv2.circle(img, right, 7, (40, 220, 40), -1)
        frames.append(img)
        centres[i] = [left, right]
    return frames, centres


def test_sam2_refuses_a_missing_checkpoint_and_an_unknown_config(tmp_path: Path):
    with pytest.raises(CheckpointNotFound) as err:
        Sam2Tracker(checkpoint=tmp_path / "nope.pt")
    assert isinstance(err.value, NotFound) and "nope.pt" in str(err.value)
    tracker = Sam2Tracker(config="configs/sam2.1/no_such_model.yaml", checkpoint=None, device="cpu")
    frames, _ = synthetic_frames(2)
    with pytest.raises(UnknownSam2Config):
        tracker.track(frames, {"left": GripperPrompt(point=(30, 40))})


def test_sam2_refuses_a_file_that_is_no_checkpoint_for_the_config(tmp_path: Path):
    import torch

    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    wrong = tmp_path / "wrong.pt"
    torch.save({"model": {"something_else": torch.zeros(1)}}, wrong)
    for path in (junk, wrong):
        tracker = Sam2Tracker(checkpoint=path, device="cpu", image_size=128)
        with pytest.raises(InvalidCheckpoint) as err:
            tracker.predictor  # noqa: B018
        assert path.name in str(err.value)


def test_sam2_refuses_bad_frames_and_prompts():
    tracker = Sam2Tracker(checkpoint=None, device="cpu", image_size=256)
    frames, _ = synthetic_frames(2)
    with pytest.raises(InvalidFrames):
        tracker.track([], {"left": GripperPrompt(point=(30, 40))})
    with pytest.raises(InvalidFrames):
        tracker.track([frames[0], frames[1][:50]], {"left": GripperPrompt(point=(30, 40))})
    with pytest.raises(InvalidFrames):
        tracker.track([f.astype(np.float32) for f in frames], {"left": GripperPrompt(point=(30, 40))})
    with pytest.raises(InvalidPrompt):
        tracker.track(frames, {})
    with pytest.raises(InvalidPrompt):
        tracker.track(frames, {"left": GripperPrompt(point=(500, 40))})
    assert tracker._predictor is None  # nothing was built for input that was refused


def test_sam2_runs_end_to_end_with_random_weights():
    """Predictor construction, prompting (point and box), propagation, mask to centroid.

    Random weights cannot find the grippers, so this checks the structure of the output, not
    where the tracks are (that is :func:`test_sam2_tracks_grippers_with_a_real_checkpoint`).
    """
    import torch

    torch.manual_seed(0)
    frames, _ = synthetic_frames(5)
    tracker = Sam2Tracker(checkpoint=None, device="cpu", stride=2, image_size=256, max_area_fraction=1.0)
    prompts = {"left": GripperPrompt(point=(30, 40)), "right": GripperPrompt(box=(93, 63, 107, 77))}
    calls = []
    tracks = tracker.track(frames, prompts, progress=lambda done, total: calls.append((done, total)))
    assert isinstance(tracks, GripperTracks)
    assert tracks.grippers == ("left", "right")
    np.testing.assert_array_equal(tracks.frame_indices, [0, 2, 4])  # stride 2 over 5 frames
    assert tracks.positions.shape == (3, 2, 2) and tracks.valid.shape == (3, 2)
    assert tracks.valid.dtype == bool
    assert tracks.image_size == (96, 128)
    assert calls == [(1, 3), (2, 3), (3, 3)]
    # valid exactly where there is a centroid, and every centroid lies on the frame
    assert np.array_equal(np.isfinite(tracks.positions).all(axis=2), tracks.valid)
    p = tracks.positions[tracks.valid]
    assert ((p[:, 0] >= 0) & (p[:, 0] <= 127) & (p[:, 1] >= 0) & (p[:, 1] <= 95)).all()

    # the same predictor serves the next episode; a mask larger than any gripper is no detection
    predictor = tracker.predictor
    tracker.max_area_fraction = 1e-6
    rejected = tracker.track(frames[:3], prompts)
    assert tracker.predictor is predictor
    np.testing.assert_array_equal(rejected.frame_indices, [0, 2])
    assert not rejected.valid.any() and np.isnan(rejected.positions).all()


@pytest.mark.skipif(
    not os.environ.get(SAM2_CHECKPOINT_ENV),
    reason=f"needs real SAM2 weights: set {SAM2_CHECKPOINT_ENV} to a local checkpoint (random weights cannot track)",
)
def test_sam2_tracks_grippers_with_a_real_checkpoint():
    frames, centres = synthetic_frames(12, height=192, width=256)
    config = os.environ.get("RAC_SAM2_CONFIG", "configs/sam2.1/sam2.1_hiera_t.yaml")
    tracker = Sam2Tracker(config=config, checkpoint=os.environ[SAM2_CHECKPOINT_ENV], stride=1)
    prompts = {"left": GripperPrompt(point=tuple(centres[0, 0])), "right": GripperPrompt(point=tuple(centres[0, 1]))}
    tracks = tracker.track(frames, prompts)
    assert tracks.valid.mean() > 0.9
    err = np.linalg.norm(tracks.positions - centres[tracks.frame_indices], axis=2)[tracks.valid]
    assert err.mean() < 3.0, f"mean pixel error {err.mean():.2f}"
