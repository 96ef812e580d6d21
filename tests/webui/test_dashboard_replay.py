"""The dashboard's replay says why it is empty: no frames at all, or frames recorded without cameras."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from rac_core.vocabulary import Actor, SegmentKind
from storage.framestore import Frame, FrameStore
from storage.repositories import episodes as episodes_repo
from tests.webui.history import build_history


def _frames(store: FrameStore, episode_id: int, n: int, image: np.ndarray | None = None) -> None:
    with store.open_writer(episode_id) as writer:
        for i in range(n):
            writer.append(Frame(frame_index=i, t_wall=1000.0 + i / 60, t_sim=i / 60,
                                state=np.zeros(39, np.float32), action=np.zeros(14, np.float32),
                                actor=Actor.HUMAN, segment=SegmentKind.DEMO,
                                cameras={} if image is None else {"overhead": image}))


def _show(view, episode_id: int) -> tuple[str, np.ndarray]:
    view.episode.value = next(o for o in view.episode.options if o.startswith(f"{episode_id}:"))
    view.show_episode()
    return view.replay.label, view.replay.image


def test_an_empty_replay_says_why(sqlite_db, tmp_path):
    import viser

    from webui.dashboard import DashboardView
    from webui.live import free_port

    h = build_history(sqlite_db)
    with sqlite_db.session() as s:
        with_images, no_cameras, no_frames = (
            e.id for e in episodes_repo.list_episodes(s, experiment_id=h.experiment_id, limit=3).items)
    store = FrameStore(tmp_path / "frames")
    _frames(store, with_images, 5, np.full((48, 64, 3), 90, np.uint8))
    _frames(store, no_cameras, 30)
    server = viser.ViserServer(host="127.0.0.1", port=free_port(), verbose=False)
    try:
        view = DashboardView(SimpleNamespace(gui=server.gui), sqlite_db, store)
        view.refresh(force=True)
        label, image = _show(view, with_images)
        assert label == "frame 0: human / demo" and abs(float(image.mean()) - 90) < 3
        label, image = _show(view, no_cameras)
        assert label == (f"episode {no_cameras} has 30 frames but no camera images: it was recorded without "
                         "cameras (rac collect --cameras none, or a station without cameras)")
        assert (image == 255).all()  # a blank picture, not the previous episode's last frame
        label, _ = _show(view, no_frames)
        assert label == f"episode {no_frames} has no recorded frames: nothing to replay"
    finally:
        server.stop()
