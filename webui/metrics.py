"""The operator console's part of ``GET /metrics``: what each signed-in browser is sent.

:class:`ConsoleCollector` reads the console's per-client counters (``_ClientView.images_sent``,
``frames_dropped``, ``in_flight``) at each scrape; the composition root (``rac_app.serve``)
registers it in the app's registry while the console runs. Label ``client`` is viser's client id
(a browser tab), ``user`` who signed in there, ``station`` the station it shows. The camera
publish rate per client is ``rate(rac_console_frame_sets_sent_total[1m])``.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector


class ConsoleCollector(Collector):
    """Per-client camera publishing counters of one :class:`webui.console.OperatorConsole`."""

    def __init__(self, console: Any) -> None:
        self.console = console  # anything with views() -> the signed-in clients' views

    def collect(self) -> Iterator[Metric]:
        labels = ["client", "user", "station"]
        sent = CounterMetricFamily("rac_console_frame_sets_sent", "Camera frame sets sent to a console client",
                                   labels=labels)
        dropped = CounterMetricFamily(
            "rac_console_frames_left_out", "Newer camera frames left out because the page had not taken in "
            "the ones in flight", labels=labels)
        in_flight = GaugeMetricFamily("rac_console_frame_sets_in_flight",
                                      "Frame sets sent that the page has not taken in yet", labels=labels)
        clients = GaugeMetricFamily("rac_console_clients", "Signed-in console clients")
        views = self.console.views()
        for view in views:
            values = [str(view.client.client_id), view.principal.name,
                      "" if view.station_id is None else str(view.station_id)]
            sent.add_metric(values, view.images_sent)
            dropped.add_metric(values, view.frames_dropped)
            in_flight.add_metric(values, max(0, view.in_flight))
        clients.add_metric([], len(views))
        yield from (sent, dropped, in_flight, clients)
