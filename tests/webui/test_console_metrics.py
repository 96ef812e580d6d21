"""The console's per-client counters in the Prometheus exposition."""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from webui.metrics import ConsoleCollector


@dataclass
class _View:
    client: SimpleNamespace
    principal: SimpleNamespace
    station_id: int | None
    images_sent: int
    frames_dropped: int
    confirmed: int

    @property
    def in_flight(self) -> int:
        return self.images_sent - self.confirmed


class _Console:
    def __init__(self) -> None:
        self.clients: list[_View] = []

    def views(self) -> list[_View]:
        return list(self.clients)


def _samples(registry: CollectorRegistry) -> dict[tuple[str, tuple], float]:
    text = generate_latest(registry).decode()
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for f in text_string_to_metric_families(text) for s in f.samples}


def test_each_signed_in_client_has_its_sent_left_out_and_in_flight_counts():
    console = _Console()
    registry = CollectorRegistry()
    registry.register(ConsoleCollector(console))
    assert _samples(registry)[("rac_console_clients", ())] == 0
    console.clients = [
        _View(SimpleNamespace(client_id=3), SimpleNamespace(name="ana"), 1, images_sent=120, frames_dropped=4,
              confirmed=119),
        _View(SimpleNamespace(client_id=7), SimpleNamespace(name="bob"), None, images_sent=0, frames_dropped=0,
              confirmed=0),
    ]
    got = _samples(registry)
    ana = (("client", "3"), ("station", "1"), ("user", "ana"))
    assert got[("rac_console_frame_sets_sent_total", ana)] == 120
    assert got[("rac_console_frames_left_out_total", ana)] == 4
    assert got[("rac_console_frame_sets_in_flight", ana)] == 1
    assert got[("rac_console_frame_sets_sent_total", (("client", "7"), ("station", ""), ("user", "bob")))] == 0
    assert got[("rac_console_clients", ())] == 2
