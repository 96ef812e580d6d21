"""Metrics benchmark: the control loop's lateness with and without a Prometheus scraper polling.

Runs the API (uvicorn, in this process, on a loopback port) and a simulated station (three
cameras recorded at 15 Hz through the frame store, the weak scripted policy inferring through
the chunk runner) exactly as ``rac serve`` wires them. The loop's lateness is measured over
windows of ``--seconds`` while an intervention episode runs, alternating: no scraper, then a
scraper process that GETs ``/metrics`` over HTTP every ``--interval`` seconds (100 ms by default,
150 times Prometheus's usual 15 s), and so on for ``--repeats`` pairs, so both see the same
machine load. Each window prints ticks, late ticks (> 2 ms), dropped ticks, p50/p99/max lateness;
the scraper windows also the scrape's own latency and the size of the exposition.

Usage: ``MUJOCO_GL=egl python bench/bench_metrics.py [--seconds 8] [--interval 0.1] [--repeats 2]``
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import uvicorn  # noqa: E402

from rac_core.arbitration import Event  # noqa: E402
from rac_core.scripted_policies import WeakExpertPolicy  # noqa: E402
from rac_core.sim.env import SimBackend, SimConfig  # noqa: E402
from rac_core.station import LATE_TOLERANCE_S  # noqa: E402
from rac_core.vocabulary import EpisodeMode, Protocol  # noqa: E402
from server.api.app import create_app  # noqa: E402
from server.settings import Settings  # noqa: E402
from server.station.service import StationService  # noqa: E402
from storage import migrate  # noqa: E402
from storage.repositories import budget, experiments, stations, tasks  # noqa: E402

TOKEN = "bench-metrics-scrape-token"  # RAC_METRICS_TOKEN of the benchmark's app


def pct(values, q):
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The scraper is a process of its own, as a Prometheus server is: only the server side of each
# scrape shares the station's interpreter lock.
SCRAPER = """
import json, sys, time, urllib.request
url, token, interval, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
request = urllib.request.Request(url, headers={"Authorization": "Bearer " + token})
latencies, sizes, failures = [], [], 0
due = time.perf_counter()
end = due + seconds
while time.perf_counter() < end:
    started = time.perf_counter()
    try:
        with urllib.request.urlopen(request, timeout=5) as r:
            sizes.append(len(r.read()))
        latencies.append((time.perf_counter() - started) * 1000.0)
    except OSError:
        failures += 1
    due += interval
    time.sleep(max(0.0, due - time.perf_counter()))
print(json.dumps({"latencies_ms": latencies, "sizes": sizes, "failures": failures}))
"""


class Scraper:
    """A process GETting /metrics every ``interval`` seconds for ``seconds``, on a fixed schedule."""

    def __init__(self, url: str, interval: float, seconds: float) -> None:
        self.process = subprocess.Popen([sys.executable, "-c", SCRAPER, url, TOKEN, str(interval), str(seconds)],
                                        stdout=subprocess.PIPE, text=True)
        self.latencies_ms: list[float] = []
        self.sizes: list[int] = []
        self.failures = 0

    def finish(self) -> None:
        """Wait for the scraper's end and read its figures."""
        out = json.loads(self.process.communicate(timeout=60)[0] or "{}")
        self.latencies_ms, self.sizes = out.get("latencies_ms", []), out.get("sizes", [])
        self.failures = out.get("failures", 0)


def build(tmp: Path, camera_size: int):
    """The app, its live sim station, and the round its episodes record into."""
    url = f"sqlite:///{tmp / 'rac.db'}"
    migrate.upgrade(url)
    app = create_app(Settings(data_dir=tmp, database_url=url, metrics_token=TOKEN))
    db = app.state.db
    with db.session() as s:
        station = stations.create_station(s, name="sim-bench")
        task = tasks.create_task(s, name="bimanual-assembly", subtasks=["insert", "seat", "place"])
        exp = experiments.create_experiment(s, name="bench", task_id=task.id, protocol=Protocol.RAC,
                                            round_budget=10_000_000, num_rounds=2)
        budget.close_round(s, budget.open_round(s, exp.id).id)
        round_id, station_id = budget.open_round(s, exp.id).id, station.id
    backend = SimBackend(SimConfig(cameras=("overhead", "left_wrist", "right_wrist"),
                                   image_size=(camera_size, camera_size), episode_seconds=600))
    service = StationService(station_id, db, app.state.frames, backend, max_episode_s=600,
                             policy_for=lambda _exp: WeakExpertPolicy(backend, failure_rate=0.0))
    app.state.stations.add(service)
    return app, service, round_id


def window(service: StationService, round_id: int, seconds: float) -> tuple[list[float], int]:
    """Lateness (ms) of the ticks run during ``seconds`` and the slots dropped meanwhile; an
    episode that ends inside the window is followed by the next one."""
    late: list[float] = []
    dropped = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        while service.loop.busy:
            time.sleep(0.02)
        service.start_episode(round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
        while service.loop.snapshot().phase != "policy" and service.loop.busy:
            time.sleep(0.01)
        service.loop.stats.late_ms.clear()  # this episode's ticks from here on
        dropped0 = service.loop.stats.dropped_ticks
        while time.monotonic() < end and service.loop.busy:
            time.sleep(0.05)
        late += service.loop.stats.late_ms
        dropped += service.loop.stats.dropped_ticks - dropped0
    try:
        service.request(Event.OPERATOR_ABORT)
    except Exception:  # it may have ended on its own
        pass
    return late, dropped


def describe(name: str, late: list[float], dropped: int, base_p99: float | None) -> str:
    over = sum(x > LATE_TOLERANCE_S * 1000.0 for x in late)
    ratio = f"  p99 {pct(late, 99) / base_p99:.2f}x no-scraper" if base_p99 else ""
    return (f"{name:<22} ticks {len(late):5d}  late>2ms {over:4d} ({over / max(1, len(late)):5.1%})  dropped {dropped:3d}"
            f"  p50 {pct(late, 50):5.2f} ms  p99 {pct(late, 99):6.2f} ms  max {max(late, default=float('nan')):6.2f} ms"
            f"{ratio}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each measurement window (s)")
    parser.add_argument("--interval", type=float, default=0.1, help="scrape interval (s)")
    parser.add_argument("--repeats", type=int, default=2, help="pairs of windows (no scraper, scraper)")
    parser.add_argument("--camera-size", type=int, default=224, help="camera image side (pixels)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        app, service, round_id = build(Path(tmp), args.camera_size)
        port = free_port()
        server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True, name="uvicorn")
        thread.start()
        while not server.started:
            time.sleep(0.05)
        url = f"http://127.0.0.1:{port}/metrics"
        # FastAPI builds its route table on the first request that walks it (about a second with the
        # interpreter lock held, whatever the route): warm it up before measuring
        httpx.get(url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30).raise_for_status()
        print(f"station at {service.loop.config.control_hz:.0f} Hz, 3 cameras {args.camera_size}x{args.camera_size} "
              f"recorded at 15 Hz; windows of {args.seconds:.0f} s; scraper every {args.interval * 1000:.0f} ms "
              f"(control thread nice {service.loop.control_nice})")
        quiet: list[float] = []
        loud: list[float] = []
        quiet_dropped = loud_dropped = 0
        scrapes: list[float] = []
        sizes: list[int] = []
        for k in range(args.repeats):
            late, dropped = window(service, round_id, args.seconds)
            quiet += late
            quiet_dropped += dropped
            print(describe(f"no scraper #{k + 1}", late, dropped, None))
            scraper = Scraper(url, args.interval, args.seconds + 1.0)
            late, dropped = window(service, round_id, args.seconds)
            scraper.finish()
            loud += late
            loud_dropped += dropped
            scrapes += scraper.latencies_ms
            sizes += scraper.sizes
            print(describe(f"scraper #{k + 1}", late, dropped, pct(quiet, 99))
                  + f"  ({len(scraper.latencies_ms)} scrapes, {scraper.failures} failed)")
        base = pct(quiet, 99)
        print("--- all windows")
        print(describe("no scraper", quiet, quiet_dropped, None))
        print(describe(f"scraper {args.interval * 1000:.0f} ms", loud, loud_dropped, base))
        print(f"scrape latency p50 {pct(scrapes, 50):.1f} ms  p99 {pct(scrapes, 99):.1f} ms  "
              f"max {max(scrapes, default=float('nan')):.1f} ms; exposition {int(np.mean(sizes)) if sizes else 0} bytes")
        server.should_exit = True
        thread.join(10)
        app.state.stations.stop_all()


if __name__ == "__main__":
    main()
