"""The console at 1400x900 in Chromium: the camera views fill their panel and none is cut off, and
viser's software-WebGL notice does not cover the 3D view."""

from __future__ import annotations

import pytest

from tests.waiting import wait_for
from tests.webui.conftest import sign_in

pytestmark = [pytest.mark.slow, pytest.mark.browser]

CAMERA_BOXES = """() => [...document.querySelectorAll("img[src^='blob:']")].slice(0, 3).map(img => {
  // each camera view, and the width of the scrolling panel it sits in
  let panel = img.parentElement;
  while (panel && !panel.classList.contains("mantine-ScrollArea-viewport")) panel = panel.parentElement;
  const r = img.getBoundingClientRect();
  return {top: r.top, bottom: r.bottom, width: r.width, panel: panel ? panel.getBoundingClientRect().width : 0};
})"""


def test_the_camera_views_fill_their_panel_and_can_all_be_seen_at_900_px(stack, browser, artifacts):
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        sign_in(page, stack.console_url, stack.world.operator_token)
        page.get_by_text("CLUTCH RELEASED").wait_for(timeout=30_000)
        boxes = wait_for(lambda: page.evaluate(CAMERA_BOXES), lambda b: len(b) == 3 and all(x["width"] > 0 for x in b),
                         30, "the three camera views did not arrive", 0.2)
        for box in boxes:  # as wide as the panel (less its padding), not 224 px in a 340 px panel
            assert box["width"] >= 0.9 * box["panel"] > 250, boxes
        last = page.locator("img[src^='blob:']").nth(2)
        last.scroll_into_view_if_needed()
        seen = last.bounding_box()
        page.screenshot(path=str(artifacts / "console_layout_1400x900.png"))
        # whole, once the panel is scrolled (within a pixel: boxes have sub-pixel edges)
        assert seen is not None and seen["y"] >= 0 and seen["y"] + seen["height"] <= 901, seen
        # Chromium here draws WebGL in software: viser's notice exists but is not shown over the view
        notice = page.locator("#webgl-software-rendering")
        assert notice.count() == 0 or not notice.is_visible()
    finally:
        page.close()
