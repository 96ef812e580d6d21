"""The supervisor dashboard in headless Chromium, after two rounds built through the repositories."""

from __future__ import annotations

import base64

import numpy as np
import pytest

from rac_core.vocabulary import Actor, SegmentKind
from storage.framestore import Frame
from tests.webui.conftest import sign_in
from tests.waiting import wait_for, wait_until
from tests.webui.history import build_history
from webui.dashboard import png_to_rgb

pytestmark = [pytest.mark.slow, pytest.mark.browser]

FIGURES = """async () => {
  // every PNG figure on the page (the camera views are JPEG), as base64
  const out = [];
  for (const img of document.querySelectorAll("img[src^='blob:']")) {
    const bytes = new Uint8Array(await (await fetch(img.src)).arrayBuffer());
    if (bytes[0] !== 0x89 || bytes[1] !== 0x50) continue;
    let s = "";
    for (const b of bytes) s += String.fromCharCode(b);
    out.push(btoa(s));
  }
  return out;
}"""


def record_frames(store, episode_id: int, n: int = 12) -> np.ndarray:
    """Frames with an overhead image on every tick; the image brightens with the frame index."""
    with store.open_writer(episode_id) as writer:
        for i in range(n):
            image = np.full((48, 64, 3), 10 + 20 * i, np.uint8)
            writer.append(Frame(frame_index=i, t_wall=1000.0 + i / 60, t_sim=i / 60,
                                state=np.zeros(39, np.float32), action=np.zeros(14, np.float32),
                                actor=Actor.HUMAN if i >= 6 else Actor.POLICY,
                                segment=SegmentKind.RECOVERY if i >= 6 else SegmentKind.POLICY,
                                cameras={"overhead": image}))
    return image


def wait_for_view(stack, timeout: float = 30.0):
    views = wait_for(lambda: [v for v in stack.console.views() if v.dashboard is not None], bool, timeout,
                     "the supervisor's dashboard was not built", 0.2)
    return views[-1]


def test_supervisor_sees_the_learning_curve_and_curates(stack, browser, artifacts):
    history = build_history(stack.db)
    with stack.db.session() as s:
        from storage.repositories import episodes as episodes_repo

        first = episodes_repo.list_episodes(s, experiment_id=history.experiment_id, limit=1).items[0].id
    record_frames(stack.store, first)
    page = browser.new_page(viewport={"width": 1200, "height": 1000})
    try:
        sign_in(page, stack.console_url, stack.world.supervisor_token)
        tab = page.get_by_role("tab", name="Dashboard")
        tab.wait_for(timeout=30_000)
        tab.click(force=True)
        view = wait_for_view(stack)
        # the learning curve arrives as a PNG figure with the success-rate line (matplotlib's blue)
        def learning_curves() -> list:
            pngs = [png_to_rgb(base64.b64decode(b)) for b in page.evaluate(FIGURES)]
            return [im for im in pngs if im.shape == (360, 600, 3)
                    and (np.abs(im.astype(int) - (31, 119, 180)).sum(axis=2) < 30).sum() > 100]

        wait_until(learning_curves, 40, "no learning curve among the figures", 0.5)
        page.get_by_text(f"{history.experiment_name}").first.wait_for(timeout=10_000)
        page.screenshot(path=str(artifacts / "dashboard.png"), full_page=True)
        png = view.dashboard.png("learning_curve")
        assert png is not None and png[:4] == b"\x89PNG"  # what "Download learning_curve.png" sends
        (artifacts / "learning_curve.png").write_bytes(png)

        # replay: the recorded overhead frame and its labels
        dash = view.dashboard
        dash.episode.value = next(o for o in dash.episode.options if o.startswith(f"{first}:"))
        dash.show_episode()
        dash.frame.value = 8
        dash.show_frame()
        assert dash.replay.label == "frame 8: human / recovery"
        assert abs(float(dash.replay.image.mean()) - (10 + 20 * 8)) < 3

        # curation: exclude with a reason; a missing reason is refused
        assert not dash.curate(first, exclude=True, reason="  ")
        assert dash.curate(first, exclude=True, reason="gripper slipped in the demo")
        with stack.db.session() as s:
            ep = episodes_repo.get_episode(s, first)
            assert ep.excluded and ep.exclude_reason == "gripper slipped in the demo"
    finally:
        page.close()


def test_operators_get_no_dashboard(stack, browser):
    page = browser.new_page()
    try:
        sign_in(page, stack.console_url, stack.world.operator_token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        assert page.get_by_role("tab", name="Dashboard").count() == 0
    finally:
        page.close()
