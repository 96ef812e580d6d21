"""Observers against the control loop: the loop's dropped and late ticks while 0, 20 or 100
``/ws/station`` sockets watch the station, of an operator not assigned to it and of its own.

The server (the API on uvicorn and a sim station with three cameras, recording an intervention
episode of the hold-pose policy) runs in this process, pinned to CPU 0; the clients run in a
second process pinned to CPU 1 (``taskset -c 1``), so the figures measure what the sockets cost
the server, not what the clients cost the machine. Each window: the clients open N sockets at
once, keep reading every frame for ``--seconds``, and ask ``GET /state`` once a second; the
loop's ticks over the window give the dropped and late ticks and the p99 lateness. Sockets past
the caps (``RAC_OBSERVERS_PER_USER``, ``RAC_OBSERVERS_PER_STATION``) are refused with 4429, and
the table says how many and with which message.

One user's sockets stop at the per-user cap, so the windows above hold at most that many open.
Then the worst case the caps allow: enough unassigned operators, each opening its per-user cap,
to fill the station's cap and go one user past it (``cap``: 16 open of 20 with the defaults; no
user is past its own cap, so the 4 refused are the station's). The unassigned and the assigned
operator's windows of a count run back to back, and a last window with no socket (``- end``)
closes the run: the server serves both operators alike, and a figure that grows with the
episode's age (window after window, sockets or not) shows there rather than as a difference
between the two.

Before the first reported window, a warm-up window with no socket (``--warmup-seconds``, 10 s
by default; its figures are printed as it ends but left out of the table) takes the server's
start out of the figures: without it, two idle runs gave the first 0-socket window a p99 of 7.0
and 7.8 ms against 0.2 to 2.1 ms for the end one. The loop's CPU per tick also fell window after
window whatever the socket count (2.10 to 1.41 ms), so each line below the table compares a
window against both 0-socket baselines, the start's (``-``) and the end's (``- end``), written
``start / end``: a cost of the sockets shows in both, a drift with the episode's age as the two
differing. The end baseline's own line compares it against the start's.

Besides the wall-clock figures, each window reports CPU time, which a busy machine does not
skew much: the control thread's per tick (``loop ms/tick``: what a socket would add to the tick
itself) and that of the server's other threads per second (``rest ms/s``: the event loop, the
feed's worker threads, the frame writer; what the sockets cost the loop's core). ``gc`` counts
the server process's garbage collections in the window, any thread's (a collection stops every
thread, the loop's too), and the longest one's milliseconds: a window whose p99 stands out with a
long collection in it shows the collector, not the sockets.

Usage: python bench/bench_observers.py [--seconds 30] [--counts 0,20,100] [--warmup-seconds 10]
                                      [--no-cap-window]
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SERVER_CPU, CLIENT_CPU = 0, 1


# -- the clients (a second process) ----------------------------------------------------------------


def _resolved(result: dict, opened: asyncio.Event, outcome: str) -> None:
    """Count one socket's answer (accepted, refused, failed); the window opens once all have one."""
    result[outcome] += 1
    if result["accepted"] + result["refused"] + result["failed"] >= result["n"]:
        opened.set()


async def _observe(url: str, token: str, seconds: float, result: dict, opened: asyncio.Event) -> None:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    try:
        async with connect(url, subprotocols=["rac.v1", f"rac.token.{token}"], open_timeout=30, max_size=None) as ws:
            first = json.loads(await ws.recv())
            if first.get("type") == "error":
                result["message"] = first.get("message")
                result["messages"].add(first.get("message"))
                _resolved(result, opened, "refused")
                try:
                    await ws.recv()
                except ConnectionClosed as exc:
                    result["codes"].add(exc.rcvd.code if exc.rcvd else None)
                return
            _resolved(result, opened, "accepted")
            result["frames"] += 1
            await opened.wait()
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                try:
                    await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
                    result["frames"] += 1
                except TimeoutError:
                    break
    except (OSError, ConnectionClosed) as exc:
        result["message"] = f"{type(exc).__name__}: {exc}"
        _resolved(result, opened, "failed")


async def _state_latency(api: str, station: int, token: str, seconds: float, result: dict) -> None:
    import httpx

    async with httpx.AsyncClient(headers={"Authorization": f"Bearer {token}"}, timeout=30) as client:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t0 = time.monotonic()
            r = await client.get(f"{api}/api/v1/stations/{station}/state")
            if r.status_code == 200:
                result["state_ms"].append((time.monotonic() - t0) * 1000)
            await asyncio.sleep(1.0)


async def _clients(api: str, station: int, tokens: list[str], n: int, seconds: float) -> dict:
    """``n`` sockets, the i-th one of user ``tokens[i // per]`` where each user opens ``n / len(tokens)``."""
    ws_url = api.replace("http://", "ws://") + f"/ws/station/{station}"
    result = {"n": n, "accepted": 0, "refused": 0, "failed": 0, "frames": 0, "message": None, "messages": set(),
              "codes": set(), "state_ms": []}
    opened = asyncio.Event()
    if n == 0:
        opened.set()
    per = max(1, -(-n // len(tokens)))
    tasks = []
    for i in range(n):
        tasks.append(asyncio.create_task(_observe(ws_url, tokens[i // per], seconds, result, opened)))
    await asyncio.wait_for(opened.wait(), timeout=60)
    print(json.dumps({"ready": True}), flush=True)  # the server's window starts now
    await _state_latency(api, station, tokens[0], seconds, result)
    await asyncio.gather(*tasks)
    result["codes"] = sorted(c for c in result["codes"] if c is not None)
    result["messages"] = sorted(result["messages"])
    return result


def client_main(api: str, station: int, tokens: str, n: int, seconds: float) -> None:
    print(json.dumps(asyncio.run(_clients(api, station, tokens.split(","), n, seconds))), flush=True)


# -- the server (this process) --------------------------------------------------------------------------


class Server:
    """The API and a live sim station on a free loopback port, in this process."""

    def __init__(self, root: Path, camera_size: int) -> None:
        import uvicorn

        from rac_core.backend import CAMERA_NAMES
        from rac_core.scripted_policies import HoldPose
        from rac_core.sim import SimBackend, SimConfig
        from rac_core.sim_view import SimRobotView
        from server.api.app import create_app
        from server.settings import Settings
        from server.station.bootstrap import live_station
        from server.station.service import StationManager
        from storage import migrate
        from webui.live import free_port, seed_world

        self.port = free_port()
        self.settings = Settings(data_dir=root, admin_token="bench-observers-admin-token", host="127.0.0.1",
                                 port=self.port, max_episode_s=3600)
        migrate.upgrade(self.settings.resolved_database_url)
        self.app = create_app(self.settings)
        self.world = seed_world(self.app.state.db)
        backend = SimBackend(SimConfig(cameras=CAMERA_NAMES, episode_seconds=3600,
                                       image_size=(camera_size, camera_size)))
        manager = StationManager()
        self.service = live_station(self.world.station_id, self.app.state.db, self.app.state.frames, backend,
                                    manager, policy_for=lambda _exp: HoldPose(), max_episode_s=3600,
                                    view=SimRobotView(backend))  # wired as `rac serve` wires sim-1
        self.app.state.stations = self.manager = manager
        self.server = uvicorn.Server(uvicorn.Config(self.app, host="127.0.0.1", port=self.port, log_level="warning",
                                                    lifespan="off"))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if time.monotonic() > deadline:
                raise TimeoutError("uvicorn did not start")
            time.sleep(0.1)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def unassigned_operators(self, count: int) -> list[str]:
        """Tokens of ``count`` new operators assigned to no station (made as ``rac user create`` makes them)."""
        from rac_core.vocabulary import Role
        from server.api.auth import hash_token, new_token
        from storage.repositories import users

        tokens = []
        with self.app.state.db.session() as s:
            for _ in range(count):
                user = users.create_user(s, name=f"watcher-{len(tokens) + 1}", role=Role.OPERATOR)
                tokens.append(new_token())
                users.create_token(s, user.id, token_hash=hash_token(tokens[-1]), name="bench")
        return tokens

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        self.manager.stop_all()
        self.app.state.db.dispose()


class GcPauses:
    """Every garbage collection of this process from now on: its generation and milliseconds."""

    def __init__(self) -> None:
        self.pauses: list[tuple[int, float]] = []
        self._started: float | None = None
        gc.callbacks.append(self._on)

    def _on(self, phase: str, info: dict) -> None:  # the collecting thread holds the GIL: one at a time
        if phase == "start":
            self._started = time.perf_counter()
        elif self._started is not None:
            self.pauses.append((int(info["generation"]), (time.perf_counter() - self._started) * 1000))
            self._started = None



def _thread_cpu_s() -> dict[int, float]:
    """CPU time of each thread of this process so far (s), by native thread id (Linux; else empty)."""
    out = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/schedstat") as fh:
                out[int(tid)] = int(fh.read().split()[0]) / 1e9  # ns on a CPU
        except (OSError, ValueError, IndexError):
            continue  # a thread that ended meanwhile
    return out


def window(server: Server, tokens: list[str], n: int, seconds: float, pin: bool, collections: GcPauses) -> dict:
    """Run the clients (``n`` sockets shared out among ``tokens``' users) for one window; the loop's
    figures over it, the server's CPU time and what the clients saw."""
    stats = server.service.loop.stats
    loop_tid = next((t.native_id for t in threading.enumerate() if t.name == "station-loop"), None)
    command = [sys.executable, __file__, "--client", server.url, str(server.world.station_id), ",".join(tokens),
               str(n), str(seconds)]
    if pin:
        command = ["taskset", "-c", str(CLIENT_CPU), *command]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready = proc.stdout.readline()
    if not ready.strip():
        raise RuntimeError("the clients did not start")
    t0, ticks0, dropped0, late0 = time.monotonic(), stats.ticks, stats.dropped_ticks, stats.late_ticks
    cpu0, gc0 = _thread_cpu_s(), len(collections.pauses)
    out = proc.stdout.readline()
    elapsed = time.monotonic() - t0
    ticks, dropped, late = stats.ticks - ticks0, stats.dropped_ticks - dropped0, stats.late_ticks - late0
    cpu = {tid: s - cpu0.get(tid, 0.0) for tid, s in _thread_cpu_s().items()}
    loop_cpu = cpu.pop(loop_tid, float("nan"))
    lateness = list(stats.late_ms)[-ticks:] if ticks else []
    pauses = collections.pauses[gc0:]
    proc.wait(30)
    clients = json.loads(out)
    return {"n": n, "hz": ticks / elapsed, "ticks": ticks, "dropped": dropped, "late": late,
            "loop_ms_per_tick": loop_cpu * 1000 / ticks if ticks else float("nan"),
            "rest_ms_per_s": sum(cpu.values()) * 1000 / elapsed if cpu else float("nan"),
            "p50": float(np.percentile(lateness, 50)) if lateness else float("nan"),
            "p99": float(np.percentile(lateness, 99)) if lateness else float("nan"),
            "gc_n": len(pauses), "gc_max_ms": max((ms for _, ms in pauses), default=0.0), **clients}


def against_baselines(rows: list[dict]) -> list[str]:
    """One line per window after the start baseline: its p99, loop CPU and rest CPU against both
    0-socket baselines, the start's (``-``) and the end's (``- end``), written ``start / end``; the
    end baseline's own line compares it against the start's (the drift over the run)."""
    bases = {name: r for name, who in (("start", "-"), ("end", "- end")) for r in rows if r["who"] == who}
    lines = []
    for r in rows:
        against = {name: b for name, b in bases.items() if b is not r}
        if not against or r is bases.get("start"):
            continue
        p99, loop, rest = (" / ".join(format(r[key] - b[key], fmt) for b in against.values())
                           for key, fmt in (("p99", "+.2f"), ("loop_ms_per_tick", "+.3f"), ("rest_ms_per_s", "+.1f")))
        lines.append(f"{r['who']} x{r['n']}: p99 {p99} ms against 0 sockets ({' / '.join(against)}), "
                     f"{r['dropped']} dropped ticks, loop CPU {loop} ms/tick, rest {rest} ms/s")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="length of each window (s)")
    parser.add_argument("--counts", default="0,20,100", help="observer sockets per window, comma-separated")
    parser.add_argument("--warmup-seconds", type=float, default=10.0,
                        help="an unreported window with no socket before the first reported one (s); 0: none")
    parser.add_argument("--camera-size", type=int, default=224, help="camera image size (pixels)")
    parser.add_argument("--cap-window", action=argparse.BooleanOptionalAction, default=True,
                        help="end with the worst case the caps allow: the station's cap filled by several users")
    parser.add_argument("--client", nargs=5, metavar=("API", "STATION", "TOKEN", "N", "SECONDS"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.client:
        api, station, token, n, seconds = args.client
        client_main(api, int(station), token, int(n), float(seconds))
        return

    from rac_core.vocabulary import EpisodeMode

    pin = (os.cpu_count() or 1) >= 2 and shutil.which("taskset") is not None
    if pin:
        os.sched_setaffinity(0, {SERVER_CPU})  # before any thread starts: they all inherit it
    counts = [int(c) for c in args.counts.split(",")]
    root = Path(tempfile.mkdtemp(prefix="bench-observers-"))
    collections = GcPauses()
    server = Server(root, args.camera_size)
    rows = []
    try:
        world = server.world
        server.service.start_episode(world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
        deadline = time.monotonic() + 60
        while not server.service.loop.snapshot().running:
            if time.monotonic() > deadline:
                raise TimeoutError("the episode did not start")
            time.sleep(0.1)
        time.sleep(2.0)  # past the episode's first ticks (reset, first chunk)
        if args.warmup_seconds > 0:  # the server's warm-up, in no reported window
            warm = window(server, [world.other_operator_token], 0, args.warmup_seconds, pin, collections)
            print(f"  {'warm-up':>10}    0 sockets for {args.warmup_seconds:g} s (not in the table): "
                  f"p99 {warm['p99']:.2f} ms, loop {warm['loop_ms_per_tick']:.3f} ms/tick", flush=True)
        plan = [("-", 0, [world.other_operator_token])] if 0 in counts else []
        plan += [(who, n, [world.operator_token if who == "assigned" else world.other_operator_token])
                 for n in counts if n for who in ("unassigned", "assigned")]
        if args.cap_window:
            per_user, per_station = server.settings.observers_per_user, server.settings.observers_per_station
            users = -(-per_station // per_user) + 1  # enough to fill the station's cap, and one more
            plan.append(("cap", users * per_user, server.unassigned_operators(users)))
        if 0 in counts:
            plan.append(("- end", 0, [world.other_operator_token]))
        for who, n, tokens in plan:
            row = window(server, tokens, n, args.seconds, pin, collections)
            row["who"] = who
            row["users"] = len(tokens)
            rows.append(row)
            print(f"  {who:>10} {n:>4} sockets of {len(tokens)} user(s): {row['accepted']} open, "
                  f"{row['dropped']} dropped, p99 {row['p99']:.2f} ms", flush=True)
    finally:
        server.stop()
        shutil.rmtree(root, ignore_errors=True)

    print(f"\nObservers and the 60 Hz loop: {args.seconds:g} s per window, cameras {args.camera_size}px, "
          f"server on CPU {SERVER_CPU}, clients on CPU {CLIENT_CPU}" if pin else "\n(not pinned: fewer than 2 CPUs)")
    print(f"caps: {server.settings.observers_per_user} per user, {server.settings.observers_per_station} per station")
    head = (f"{'observer':>10} {'users':>5} {'sockets':>7} {'open':>5} {'refused':>7} {'loop Hz':>7} {'dropped':>7} "
            f"{'late':>5} {'p50 ms':>6} {'p99 ms':>6} {'loop ms/tick':>12} {'rest ms/s':>9} "
            f"{'gc n/max ms':>11} {'GET /state p50/max ms':>22}")
    print(head)
    print("-" * len(head))
    for r in rows:
        state = f"{np.median(r['state_ms']):.1f} / {max(r['state_ms']):.1f}" if r["state_ms"] else "-"
        gc_figures = f"{r['gc_n']}/{r['gc_max_ms']:.1f}"
        print(f"{r['who']:>10} {r['users']:>5} {r['n']:>7} {r['accepted']:>5} {r['refused']:>7} {r['hz']:>7.1f} "
              f"{r['dropped']:>7} {r['late']:>5} {r['p50']:>6.2f} {r['p99']:>6.2f} {r['loop_ms_per_tick']:>12.3f} "
              f"{r['rest_ms_per_s']:>9.1f} {gc_figures:>11} {state:>22}")
    if args.warmup_seconds > 0:
        print(f"after a {args.warmup_seconds:g} s warm-up window with no socket, not in the table")
    for line in against_baselines(rows):
        print(line)
    codes = sorted({c for r in rows for c in r["codes"]})
    for message in sorted({m for r in rows for m in r["messages"]}):
        print(f"refused with {codes}: {message}")


if __name__ == "__main__":
    main()
