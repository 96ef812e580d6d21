"""The background transcoder beside the API: committed episodes' camera JPEGs become video.

``rac serve`` runs :func:`transcoder_service` (``rac_app.serve``): a
:class:`storage.compaction.TranscoderProcess` at nice 19 on the app's frame store, stopped with
the app, and its figures in ``GET /metrics``:

- ``rac_store_compacted_images`` / ``rac_store_compacted_episodes``: counters of what it compacted;
- ``rac_store_compaction_bytes{form}``: those episodes' size before (``jpeg``) and after (``video``);
- ``rac_store_compaction_images_per_second``: its rate while busy (images/s; one station's three
  60 Hz cameras need 180);
- ``rac_store_compaction_waiting_seconds``: time spent waiting for a station to stop recording;
- ``rac_store_episodes_pending``: episodes still in JPEG form at its last look;
- ``rac_store_transcoder_up``: 1 while its process runs.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import FastAPI
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from storage.compaction import TranscoderProcess


class TranscoderCollector(Collector):
    """Reads a transcoder process's running totals at each scrape."""

    def __init__(self, transcoder: TranscoderProcess) -> None:
        self.transcoder = transcoder

    def collect(self) -> Iterator[Metric]:
        s = self.transcoder.stats()
        up = GaugeMetricFamily("rac_store_transcoder_up", "1 while the background transcoder's process runs")
        up.add_metric([], float(self.transcoder.alive))
        yield up
        yield CounterMetricFamily("rac_store_compacted_images", "Camera images compacted into video", value=s.images)
        yield CounterMetricFamily("rac_store_compacted_episodes", "Episodes compacted into video", value=s.episodes)
        size = CounterMetricFamily("rac_store_compaction_bytes",
                                   "Size of the compacted episodes before (jpeg) and after (video)", labels=["form"])
        size.add_metric(["jpeg"], s.bytes_before)
        size.add_metric(["video"], s.bytes_after)
        yield size
        yield GaugeMetricFamily("rac_store_compaction_images_per_second",
                                "Compaction rate while busy (images/s)", value=s.images_per_s)
        yield CounterMetricFamily("rac_store_compaction_waiting_seconds",
                                  "Time the transcoder waited for a station to stop recording", value=s.waiting_s)
        yield GaugeMetricFamily("rac_store_episodes_pending", "Episodes still in JPEG form at the last look",
                                value=s.pending)


@contextmanager
def transcoder_service(app: FastAPI) -> Iterator[TranscoderProcess]:
    """Run the transcoder on ``app``'s frame store (skipping episodes its database shows recording)."""
    settings = app.state.settings
    transcoder = TranscoderProcess(settings.frames_dir, settings.resolved_database_url).start()
    collector = TranscoderCollector(transcoder)
    app.state.metrics.registry.register(collector)
    try:
        yield transcoder
    finally:
        app.state.metrics.registry.unregister(collector)
        transcoder.stop()
