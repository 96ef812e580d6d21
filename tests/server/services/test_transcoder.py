"""The background transcoder beside the API: it compacts committed episodes and shows its rate in /metrics."""

from __future__ import annotations

import multiprocessing

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from server.api.app import create_app
from server.settings import Settings
from server.services.transcoder import transcoder_service
from storage.framestore import FrameStore
from tests.server.conftest import ADMIN_TOKEN
from tests.storage.test_framestore import make_frame
from tests.waiting import wait_for

FRAMES = 40  # images on every other frame: 60 images over three cameras


def _metrics(client: TestClient) -> dict[str, float]:
    r = client.get("/metrics", headers={"Authorization": f"Bearer {ADMIN_TOKEN}"})
    assert r.status_code == 200, r.text
    return {s.name: s.value for family in text_string_to_metric_families(r.text) for s in family.samples
            if s.name.startswith("rac_store_") and not s.labels}


def test_the_served_app_compacts_committed_episodes_and_reports_it(tmp_path, sqlite_url):
    settings = Settings(data_dir=tmp_path / "data", database_url=sqlite_url, admin_token=ADMIN_TOKEN)
    store = FrameStore(settings.frames_dir, chunk_size=16)
    with store.open_writer(1) as writer:
        for i in range(FRAMES):
            writer.append(make_frame(i, cameras_every=2))
    app = create_app(settings, services=(transcoder_service,))
    try:
        with TestClient(app) as client:
            seen = wait_for(lambda: _metrics(client), lambda m: m.get("rac_store_compacted_images_total") == 60,
                            timeout=120, what="the transcoder to report 60 images compacted")
            assert store.reader(1).form == "video"
            assert seen["rac_store_transcoder_up"] == 1 and seen["rac_store_compacted_episodes_total"] == 1
            assert seen["rac_store_compaction_images_per_second"] > 0
        # stopped with the app: no transcoder process is left behind
        assert not [p for p in multiprocessing.active_children() if p.name == "rac-transcoder"]
    finally:
        app.state.db.dispose()
