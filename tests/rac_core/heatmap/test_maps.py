"""Guidance heatmaps from constructed gripper trajectories: peaks, sub-tasks, start boxes, overlay, artifact."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rac_core.errors import InvalidInput, NotFound
from rac_core.heatmap import (
    Heatmap,
    HeatmapBuilder,
    HeatmapOverlay,
    HeatmapParams,
    InvalidHeatmapArtifact,
    UnknownGripper,
    UnknownSubtask,
    build_heatmap,
    encode_png,
    visits_per_subtask,
)
from rac_core.tracking import GripperTracks, PinholeCamera, ProjectionTracker

H, W = 96, 128
F = 100.0  # focal length of the overhead camera (pixels); 1 cm on the table is 1 pixel

# where each gripper works during each sub-task, as world (x, y) on the table (metres)
DWELL = {
    0: {"left": (-0.35, 0.25), "right": (0.30, 0.20)},
    1: {"left": (-0.05, -0.05), "right": (0.35, -0.25)},
    2: {"left": (-0.40, -0.30), "right": (0.05, 0.30)},
}
FRAMES_PER_SUBTASK = 40


def overhead_camera() -> PinholeCamera:
    """1 m above the table looking straight down: u = 100 x + 63.5, v = -100 y + 47.5."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    T[:3, 3] = [0.0, 0.0, 1.0]
    return PinholeCamera(fx=F, fy=F, cx=(W - 1) / 2, cy=(H - 1) / 2, width=W, height=H, T_cam_world=T)


def pixel_of(xy: tuple[float, float]) -> np.ndarray:
    return np.array([F * xy[0] + (W - 1) / 2, -F * xy[1] + (H - 1) / 2])


def demo(seed: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One demo: each gripper moves in 10 frames to its sub-task's spot, then jitters there (1 cm)."""
    rng = np.random.default_rng(seed)
    world = {g: [] for g in ("left", "right")}
    subtask = []
    for s in sorted(DWELL):
        for g in world:
            target = np.array([*DWELL[s][g], 0.0])
            start = world[g][-1] if world[g] else np.array([0.0, 0.0, 0.0])
            for i in range(FRAMES_PER_SUBTASK):
                a = min(1.0, i / 10)
                p = (1 - a) * start + a * target
                if i >= 10:
                    p = target + np.r_[rng.normal(0, 0.01, 2), 0.0]
                world[g].append(p)
        subtask += [s] * FRAMES_PER_SUBTASK
    return {g: np.array(v) for g, v in world.items()}, np.array(subtask)


@pytest.fixture(scope="module")
def demos() -> list[tuple[GripperTracks, np.ndarray, dict[str, np.ndarray]]]:
    cam = overhead_camera()
    out = []
    for seed in range(5):
        world, subtask = demo(seed)
        tracks = ProjectionTracker(cam, world).track(None)
        out.append((tracks, subtask, world))
    return out


@pytest.fixture(scope="module")
def heatmap(demos) -> Heatmap:
    background = np.full((H, W, 3), 120, np.uint8)
    return build_heatmap(
        [(t, s) for t, s, _ in demos],
        params=HeatmapParams(sigma_px=3.0, start_frames=2, margin_px=4),
        background=background,
    )


def peak(heat: np.ndarray) -> np.ndarray:
    v, u = np.unravel_index(np.argmax(heat), heat.shape)
    return np.array([u, v], dtype=float)


def test_heatmap_peaks_where_each_gripper_went_in_each_subtask(heatmap):
    assert heatmap.subtasks == (0, 1, 2) and heatmap.grippers == ("left", "right")
    assert heatmap.episodes == 5 and heatmap.frames == 5 * 3 * FRAMES_PER_SUBTASK
    for s, spots in DWELL.items():
        for g, xy in spots.items():
            heat = heatmap.map(s, g)
            assert heat.shape == (H, W) and heat.dtype == np.float32
            assert heat.max() == pytest.approx(1.0) and heat.min() >= 0.0
            assert np.linalg.norm(peak(heat) - pixel_of(xy)) <= 2.0, (s, g)
            # the other gripper's spot in the same sub-task is cold on this gripper's map
            other = next(o for o in spots if o != g)
            ou, ov = np.rint(pixel_of(spots[other])).astype(int)
            assert heat[ov, ou] < 0.05


def test_subtask_maps_differ_and_the_pooled_map_covers_them_all(heatmap):
    maps = [heatmap.map(s) for s in heatmap.subtasks]
    for a in range(3):
        for b in range(a + 1, 3):
            overlap = float((maps[a] * maps[b]).sum() / np.sqrt((maps[a] ** 2).sum() * (maps[b] ** 2).sum()))
            assert overlap < 0.2, (a, b, overlap)
    pooled = heatmap.map()
    for spots in DWELL.values():
        for xy in spots.values():
            u, v = np.rint(pixel_of(xy)).astype(int)
            assert pooled[v, u] > 0.5


def test_start_boxes_hold_every_demo_start_and_little_else(heatmap, demos):
    for s in heatmap.subtasks:
        boxes = heatmap.start_boxes_of(s)
        assert set(boxes) == {"left", "right"}
        for g, (u0, v0, u1, v1) in boxes.items():
            for tracks, subtask, _ in demos:
                first = int(np.flatnonzero(subtask == s)[0])
                row = int(np.flatnonzero(tracks.frame_indices == first)[0])
                u, v = tracks.positions[row, tracks.grippers.index(g)]
                assert u0 <= u <= u1 and v0 <= v <= v1, (s, g, (u, v))
            assert (u1 - u0) * (v1 - v0) < 0.1 * H * W  # a region, not the whole image
        union = heatmap.start_box(s)
        assert union == (
            min(b[0] for b in boxes.values()),
            min(b[1] for b in boxes.values()),
            max(b[2] for b in boxes.values()),
            max(b[3] for b in boxes.values()),
        )
    # sub-task 1 starts where sub-task 0 ended: each gripper's box is around its own sub-task 0 spot
    for g, xy in DWELL[0].items():
        u0, v0, u1, v1 = heatmap.start_box(1, g)
        u, v = pixel_of(xy)
        assert u0 <= u <= u1 and v0 <= v <= v1
        other = next(o for o in DWELL[0] if o != g)
        ou, ov = pixel_of(DWELL[0][other])
        assert not (u0 <= ou <= u1 and v0 <= ov <= v1)


def test_only_valid_on_image_positions_count_and_stride_is_respected():
    tracks = GripperTracks(
        grippers=("left",),
        frame_indices=np.array([0, 2, 4, 6]),
        positions=np.array([[[10.0, 10.0]], [[np.nan, np.nan]], [[500.0, 10.0]], [[10.4, 9.6]]]),
        valid=np.array([[True], [False], [True], [True]]),  # frame 4 claims valid but is off the image
        image_size=(H, W),
    )
    b = HeatmapBuilder((H, W), ["left"], params=HeatmapParams(sigma_px=0.0))
    b.add_episode(tracks, np.zeros(7, dtype=int))
    hm = b.build()
    assert hm.counts.sum() == 2 and hm.counts[0, 0, 10, 10] == 2  # frames 0 and 6 round to (10, 10)
    assert hm.frames == 4
    assert visits_per_subtask(hm)[0].tolist() == [2.0]
    # an unsmoothed map is the normalised counts
    assert hm.map(0)[10, 10] == 1.0 and hm.map(0).sum() == 1.0


def test_fixed_subtasks_keep_empty_ones_and_skip_others():
    tracks = GripperTracks(
        grippers=("left", "right"),
        frame_indices=np.arange(4),
        positions=np.tile([[[5.0, 5.0], [6.0, 6.0]]], (4, 1, 1)),
        valid=np.ones((4, 2), bool),
        image_size=(H, W),
    )
    b = HeatmapBuilder((H, W), ["right", "left"], subtasks=[0, 1])
    b.add_episode(tracks, np.array([0, 0, 3, 3]))
    hm = b.build()
    assert hm.subtasks == (0, 1) and hm.grippers == ("right", "left")
    assert b.skipped_frames == 2
    assert hm.counts[0, 0, 6, 6] == 2 and hm.counts[0, 1, 5, 5] == 2  # gripper order follows the builder
    assert hm.start_box(1) is None and hm.start_boxes_of(1) == {} and not hm.map(1).any()
    assert hm.start_box(0, "left") == (0, 0, 5 + 8, 5 + 8)  # start pixel (5, 5) plus the 8 px margin, clipped
    frame = np.full((H, W, 3), 77, np.uint8)
    assert np.array_equal(HeatmapOverlay(hm).render(frame, 1), frame)  # nothing to show for an unvisited sub-task


def test_builder_refuses_mismatched_input():
    tracks = GripperTracks(
        grippers=("left",),
        frame_indices=np.arange(3),
        positions=np.zeros((3, 1, 2)),
        valid=np.ones((3, 1), bool),
        image_size=(H, W),
    )
    with pytest.raises(InvalidInput):
        HeatmapBuilder((H + 1, W), ["left"]).add_episode(tracks, np.zeros(3, int))
    with pytest.raises(InvalidInput):
        HeatmapBuilder((H, W), ["left", "right"]).add_episode(tracks, np.zeros(3, int))
    with pytest.raises(InvalidInput):
        HeatmapBuilder((H, W), ["left"]).add_episode(tracks, np.zeros(2, int))  # frame 2 has no sub-task
    with pytest.raises(InvalidInput):
        HeatmapBuilder((H, W), ["left"]).add_episode(tracks, np.zeros(3))  # float sub-task indices
    with pytest.raises(InvalidInput):
        HeatmapParams(sigma_px=-1.0)


def test_unknown_subtask_and_gripper_are_typed_errors(heatmap):
    with pytest.raises(UnknownSubtask):
        heatmap.map(7)
    with pytest.raises(UnknownGripper):
        heatmap.map(0, "middle")
    assert issubclass(UnknownSubtask, NotFound)


# ---------------------------------------------------------------------------------------------
# overlay
# ---------------------------------------------------------------------------------------------


def outlines(boxes, height: int = H, width: int = W) -> np.ndarray:
    """Pixels on the outline of any of ``boxes`` (1 px lines)."""
    m = np.zeros((height, width), bool)
    for u0, v0, u1, v1 in boxes:
        m[v0, u0 : u1 + 1] = m[v1, u0 : u1 + 1] = True
        m[v0 : v1 + 1, u0] = m[v0 : v1 + 1, u1] = True
    return m


def live_frame(height: int = H, width: int = W) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)


def test_overlay_shape_dtype_and_zero_opacity(heatmap):
    frame = live_frame()
    out = HeatmapOverlay(heatmap, opacity=0.5).render(frame, 0)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert not np.array_equal(out, frame)
    off = HeatmapOverlay(heatmap, opacity=0.0).render(frame, 0)
    assert np.array_equal(off, frame) and off is not frame
    with pytest.raises(InvalidInput):
        HeatmapOverlay(heatmap, opacity=1.5)
    with pytest.raises(InvalidInput):
        HeatmapOverlay(heatmap).render(frame.astype(np.float32), 0)


def test_overlay_blend_is_exact_where_cold_and_hot(heatmap):
    frame = live_frame()
    opacity = 0.6
    ov = HeatmapOverlay(heatmap, opacity=opacity, box_thickness=1)
    out = ov.render(frame, 1).astype(int)
    heat = np.maximum(heatmap.map(1, "left"), heatmap.map(1, "right"))  # each gripper at its own scale
    boxes = list(heatmap.start_boxes_of(1).values())
    off_box = ~outlines(boxes)
    cold = (heat == 0) & off_box
    assert cold.sum() > 1000
    assert np.array_equal(out[cold], frame[cold].astype(int))  # where no demo went the frame shows untouched
    # at the hottest pixel: (1 - a) * frame + a * colour with a = opacity
    v, u = np.unravel_index(np.argmax(heat), heat.shape)
    colour = cv2.cvtColor(cv2.applyColorMap(np.array([[255]], np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)[0, 0]
    expected = (1 - opacity) * frame[v, u] + opacity * colour.astype(float)
    assert np.abs(out[v, u] - expected).max() <= 1.0
    # in between, the colour's weight is opacity * heat
    jet = cv2.cvtColor(cv2.applyColorMap(np.rint(heat * 255).astype(np.uint8), cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    mid = (heat > 0.3) & (heat < 0.7) & off_box
    assert mid.sum() > 10
    a = (opacity * heat[mid])[:, None]
    expected_mid = (1 - a) * frame[mid] + a * jet[mid].astype(float)
    assert np.abs(out[mid] - expected_mid).max() <= 1.0
    # each gripper's start box is drawn in the box colour
    assert len(boxes) == 2 and (out[outlines(boxes)] == 255).all()


def test_overlay_on_a_bigger_live_frame_scales_heat_and_box(heatmap):
    frame = live_frame(480, 640)
    out = HeatmapOverlay(heatmap, opacity=0.7, box_colour=(0, 255, 0)).render(frame, 0)
    assert out.shape == (480, 640, 3)
    changed = np.abs(out.astype(int) - frame.astype(int)).sum(axis=2) > 0
    # most changed pixels sit around sub-task 0's spots, scaled by 5
    for xy in DWELL[0].values():
        u, v = (pixel_of(xy) + 0.5) * 5 - 0.5
        assert changed[int(v) - 5 : int(v) + 6, int(u) - 5 : int(u) + 6].mean() > 0.9
    u0, v0, u1, v1 = heatmap.start_box(0, "left")
    assert tuple(out[int(round((v0 + 0.5) * 5 - 0.5)), int((u0 + u1) * 2.5)]) == (0, 255, 0)
    # an overlay of one gripper shows only its heat and its box
    right_only = HeatmapOverlay(heatmap, opacity=0.7, gripper="right").render(frame, 0)
    lu, lv = (pixel_of(DWELL[0]["left"]) + 0.5) * 5 - 0.5
    rows, cols = slice(int(lv) - 5, int(lv) + 6), slice(int(lu) - 5, int(lu) + 6)
    assert np.array_equal(right_only[rows, cols], frame[rows, cols])


def test_render_and_png_use_the_stored_background(heatmap):
    img = heatmap.render(2, opacity=0.5)
    assert img.shape == (H, W, 3)
    cold = (heatmap.map(2) == 0) & ~outlines(heatmap.start_boxes_of(2).values())  # cold for both grippers
    assert (img[cold] == 120).all()
    png = encode_png(img)
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, img)


# ---------------------------------------------------------------------------------------------
# artifact
# ---------------------------------------------------------------------------------------------


def test_save_load_round_trip(heatmap, tmp_path: Path):
    path = heatmap.save(tmp_path / "artifacts" / "heatmap-round0")
    assert path.name == "heatmap-round0" and path.is_file()
    back = Heatmap.load(path)
    assert back.grippers == heatmap.grippers and back.subtasks == heatmap.subtasks
    assert back.params == heatmap.params
    assert (back.episodes, back.frames) == (heatmap.episodes, heatmap.frames)
    np.testing.assert_array_equal(back.counts, heatmap.counts)
    np.testing.assert_array_equal(back.start_boxes, heatmap.start_boxes)
    np.testing.assert_array_equal(back.background, heatmap.background)
    for s in heatmap.subtasks:
        np.testing.assert_array_equal(back.map(s), heatmap.map(s))
        assert back.start_boxes_of(s) == heatmap.start_boxes_of(s)

    without = Heatmap(heatmap.grippers, heatmap.subtasks, heatmap.counts, heatmap.start_boxes)
    assert Heatmap.load(without.save(tmp_path / "plain.npz")).background is None


def test_load_refuses_missing_and_foreign_files(tmp_path: Path):
    with pytest.raises(NotFound):
        Heatmap.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InvalidHeatmapArtifact):
        Heatmap.load(junk)
    other = tmp_path / "other.npz"
    with other.open("wb") as fh:
        np.savez(fh, something=np.zeros(3))
    with pytest.raises(InvalidHeatmapArtifact):
        Heatmap.load(other)
