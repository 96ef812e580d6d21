"""Action-chunk windows from the frame store through a snapshot's frame ranges."""

from __future__ import annotations

import numpy as np
import pytest

from rac_core.errors import InvalidInput
from rac_core.vocabulary import Actor, SegmentKind
from storage.framestore import Frame, FrameStore
from storage.training_data import SnapshotWindows


def _record(store: FrameStore, episode_id: int, n: int, *, camera_every: int = 4) -> None:
    with store.open_writer(episode_id) as writer:
        for i in range(n):
            cams = {}
            if i % camera_every == 0:
                cams["overhead"] = np.full((16, 16, 3), i % 256, dtype=np.uint8)
            writer.append(
                Frame(
                    frame_index=i,
                    t_wall=1000.0 + i / 60,
                    t_sim=i / 60,
                    state=np.full(4, i, dtype=np.float32),
                    action=np.full(14, i, dtype=np.float32),
                    actor=Actor.HUMAN,
                    segment=SegmentKind.DEMO,
                    privileged=np.full(3, -i, dtype=np.float32),
                    cameras=cams,
                )
            )


def test_windows_pad_at_range_ends_and_mask_the_padding(tmp_path):
    store = FrameStore(tmp_path, chunk_size=7)
    _record(store, 1, 30)
    data = SnapshotWindows(store, [{"episode_id": 1, "ranges": [[5, 12], [20, 29]]}], horizon=6, cameras=["overhead"])
    assert len(data) == 8 + 10
    first = data[0]
    assert first["state"][0] == 5 and first["privileged"][0] == -5
    np.testing.assert_array_equal(first["actions"][:, 0], [5, 6, 7, 8, 9, 10])
    assert first["action_mask"].tolist() == [1] * 6
    # frame 10 of range [5, 12]: 3 real steps, then the last included action held and masked
    tenth = data[5]
    np.testing.assert_array_equal(tenth["actions"][:, 0], [10, 11, 12, 12, 12, 12])
    assert tenth["action_mask"].tolist() == [1, 1, 1, 0, 0, 0]
    # frames 13..19 (left out of the snapshot) never appear as actions
    assert not any(13 <= a <= 19 for i in range(len(data)) for a in data[i]["actions"][:, 0])
    # the image of a frame is the newest one captured at or before it (every 4th frame here)
    assert data[5]["images"]["overhead"][0, 0, 0] in (8, 7, 9)  # JPEG of a flat 8-valued image


def test_ranges_outside_committed_frames_are_refused(tmp_path):
    store = FrameStore(tmp_path)
    _record(store, 2, 10)
    with pytest.raises(InvalidInput, match="outside its 10 committed frames"):
        SnapshotWindows(store, [{"episode_id": 2, "ranges": [[0, 10]]}], horizon=4)


def test_windows_feed_a_torch_dataloader_with_workers(tmp_path):
    torch = pytest.importorskip("torch")
    store = FrameStore(tmp_path)
    _record(store, 3, 40)
    data = SnapshotWindows(store, [{"episode_id": 3, "ranges": [[0, 39]]}], horizon=8, cameras=["overhead"])
    loader = torch.utils.data.DataLoader(data, batch_size=16, num_workers=2, shuffle=False)
    batches = list(loader)
    assert sum(b["state"].shape[0] for b in batches) == 40
    assert batches[0]["actions"].shape == (16, 8, 14)
    assert batches[0]["images"]["overhead"].shape == (16, 16, 16, 3)
