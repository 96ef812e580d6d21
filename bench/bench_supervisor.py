"""Supervisor page benchmark: page update time and server CPU, 8 stations and 20 experiments vs 1 and 1.

For each size the bench builds a fresh SQLite database through the repositories (each experiment
the dashboard tests' two-round history: demos, interventions with segments, two evaluations of
ten trials, a job with a loss history, and a failed job), starts the API (uvicorn, in this
process) with that many live sim stations (one small camera each, idle: no episode runs, so the
machine's two cores stay the page's; each station's loop window is filled with a minute of ticks,
as a station that ran for the last minute has), and opens the page in headless Debian Chromium
polling once a second (``?refresh=1000``) as an admin (who also gets users and tokens).

Figures per size:
- overview: the size of ``GET /api/v1/supervisor/overview`` and its time on the server (httpx,
  sequential, the shared cache off so every call reads the database; p50 / p95);
- page update: from the page's fetch to the drawn page (``window.racSupervisor``: fetch + parse,
  then render; p50 / p95 over the window), with the database part redrawn only when it changed;
- server CPU: this process's CPU time per wall second while the page polls (the API, the idle
  stations, the bench's own waiting), and the same with no page open, over equal windows. While
  the page polls, a training job's heartbeat changes one experiment every second, as a worker's
  does (each poll then reads that experiment again, and only that one).

Run: ``nice -n 15 .venv/bin/python bench/bench_supervisor.py [--seconds 20]``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rac_core.vocabulary import JobStatus  # noqa: E402
from tests.webui.history import build_history  # noqa: E402
from webui.live import free_port  # noqa: E402

CHROMIUM = os.environ.get("RAC_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ADMIN_TOKEN = "bench-supervisor-admin-token"
SIZES = ((1, 1), (8, 20))  # (stations, experiments)


def pct(values: list[float], q: float) -> float:
    """The q-th percentile (0-100) of ``values`` (nearest rank)."""
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))]


class Server:
    """The API on a fresh database with ``stations`` idle live sim stations and ``experiments`` histories."""

    def __init__(self, root: Path, stations: int, experiments: int) -> None:
        import uvicorn

        from rac_core.sim import SimBackend, SimConfig
        from server.api.app import create_app
        from server.settings import Settings
        from server.station.service import StationManager, StationService
        from storage import migrate
        from storage.repositories import job_queue, jobs
        from storage.repositories import stations as stations_repo

        self.port = free_port()
        settings = Settings(data_dir=root, admin_token=ADMIN_TOKEN, host="127.0.0.1", port=self.port)
        root.mkdir(parents=True, exist_ok=True)
        migrate.upgrade(settings.resolved_database_url)
        self.app = create_app(settings)
        db = self.app.state.db
        for i in range(experiments):
            history = build_history(db, name=f"bench-exp-{i}")
            with db.session() as s:
                job = jobs.enqueue_job(s, experiment_id=history.experiment_id, config={})
                job.status, job.error = JobStatus.FAILED, "CUDA out of memory: tried to allocate 2.0 GiB"
        manager = StationManager()
        for i in range(stations):
            with db.session() as s:
                sid = stations_repo.create_station(s, name=f"bench-sim-{i}").id
            backend = SimBackend(SimConfig(cameras=("overhead",), image_size=(64, 64)))
            service = StationService(sid, db, self.app.state.frames, backend)
            manager.add(service)
            for k in range(3600):  # a minute of ticks at 60 Hz, a few of them late
                service.window.on_step(SimpleNamespace(frame=SimpleNamespace(late_ms=12.0 if k % 97 == 0 else 0.4), record_cameras=k % 3 == 0))
        with db.session() as s:  # a worker trains one experiment's job: a heartbeat a second while the page polls
            self.job_id = job_queue.claim_next(s, "bench-worker").id
        self.step = 0
        self.app.state.stations = manager
        self.manager = manager
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the API did not come up")
            time.sleep(0.05)

    def heartbeat(self) -> None:
        """The training worker's progress report: one more step and loss."""
        from storage.repositories import job_queue

        self.step += 10
        with self.app.state.db.session() as s:
            job_queue.heartbeat(s, self.job_id, "bench-worker", {"step": self.step, "loss": 1.0 / (1 + self.step)})

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.manager.stop_all()
        self.app.state.db.dispose()


def overview_times(server: Server, n: int) -> tuple[list[float], list[float], int]:
    """Wall and CPU seconds per uncached overview call, and the response's size in bytes. The CPU
    time is this process's (the server's work and the client's, which only reads the bytes): on a
    loaded machine it says what the call costs where the wall time says how long it waited too."""
    import httpx

    from server.api.supervisor import OverviewCache

    cache = getattr(server.app.state, "supervisor_cache", None)
    server.app.state.supervisor_cache = OverviewCache(ttl_s=0, track_changes=False)
    times, cpu, size = [], [], 0
    with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}, timeout=120) as c:
        c.get("/api/v1/supervisor/overview").raise_for_status()  # the first call builds the response model
        for _ in range(n):
            t0, c0 = time.perf_counter(), time.process_time()
            r = c.get("/api/v1/supervisor/overview")
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            r.raise_for_status()
            size = len(r.content)
    server.app.state.supervisor_cache = cache or OverviewCache()
    return times, cpu, size


def cpu_per_s(seconds: float, during=None) -> float:
    """This process's CPU seconds per wall second over ``seconds`` (calling ``during`` every 0.5 s)."""
    c0, t0 = time.process_time(), time.monotonic()
    while time.monotonic() - t0 < seconds:
        if during is not None:
            during()
        time.sleep(0.5)
    return (time.process_time() - c0) / (time.monotonic() - t0)


def page_updates(browser, server: Server, seconds: float) -> tuple[dict, float]:
    """The page's per-update timings over ``seconds`` of polling, and the server's CPU meanwhile."""
    page = browser.new_page(viewport={"width": 1920, "height": 1080})
    page.goto(f"{server.url}/supervisor?refresh=1000#token={ADMIN_TOKEN}")
    deadline = time.monotonic() + 120
    while page.evaluate("window.racSupervisor.updates") < 2:  # signed in and drawn twice
        if time.monotonic() > deadline:
            raise TimeoutError("the page did not draw the overview")
        time.sleep(0.2)
    seen: dict[int, dict] = {}

    beats = [time.monotonic()]

    def sample() -> None:
        if time.monotonic() - beats[-1] >= 1.0:
            server.heartbeat()
            beats.append(time.monotonic())
        s = page.evaluate("({...window.racSupervisor})")
        seen[s["updates"]] = s

    cpu = cpu_per_s(seconds, sample)
    page.close()
    samples = list(seen.values())
    return {k: [s[k] for s in samples] for k in ("lastUpdateMs", "lastFetchMs", "lastRenderMs")}, cpu


def main() -> None:
    import faulthandler

    faulthandler.dump_traceback_later(600, exit=False)  # where a stuck run waits
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per size (s)")
    parser.add_argument("--calls", type=int, default=20, help="uncached overview calls per size")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    rows = []
    root = Path(tempfile.mkdtemp(prefix="bench-supervisor-"))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            for stations, experiments in SIZES:
                t0 = time.perf_counter()
                server = Server(root / f"s{stations}-e{experiments}", stations, experiments)
                print(f"{stations} stations, {experiments} experiments: built in {time.perf_counter() - t0:.1f} s",
                      flush=True)
                try:
                    times, cpu, size = overview_times(server, args.calls)
                    idle = cpu_per_s(args.seconds)
                    page, busy = page_updates(browser, server, args.seconds)
                finally:
                    server.stop()
                rows.append((stations, experiments, size, times, cpu, page, idle, busy))
            browser.close()
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print()
    print("stations experiments | overview KB | server ms p50/p95 (CPU ms p50) | page update ms p50/p95 "
          "(fetch / render p50) | updates | process CPU: no page / page polling at 1 Hz")
    for stations, experiments, size, times, cpu, page, idle, busy in rows:
        up, fe, re_ = page["lastUpdateMs"], page["lastFetchMs"], page["lastRenderMs"]
        print(f"{stations:8d} {experiments:11d} | {size / 1024:11.1f} | {1000 * pct(times, 50):7.1f} / "
              f"{1000 * pct(times, 95):6.1f} ({1000 * pct(cpu, 50):6.1f}) | {pct(up, 50):9.1f} / {pct(up, 95):6.1f} "
              f"({pct(fe, 50):.1f} / {pct(re_, 50):.1f}) | {len(up):7d} | {100 * idle:5.1f}% / {100 * busy:5.1f}% "
              "of a core")
    (s1, e1, _, t1, c1, p1, i1, b1), (s8, e8, _, t8, c8, p8, i8, b8) = rows
    print(f"\n{s8} stations and {e8} experiments against {s1} and {e1}: overview wall x"
          f"{pct(t8, 50) / pct(t1, 50):.1f}, CPU x{pct(c8, 50) / max(1e-9, pct(c1, 50)):.1f}; page update "
          f"x{pct(p8['lastUpdateMs'], 50) / pct(p1['lastUpdateMs'], 50):.1f}; process CPU the polling adds: "
          f"{100 * (b1 - i1):.1f}% -> {100 * (b8 - i8):.1f}% of a core")

if __name__ == "__main__":
    main()
