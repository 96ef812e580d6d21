"""Soak benchmark: ``rac serve`` under mixed use for a bounded time; does anything grow?

Starts ``rac serve`` as a process of its own (a temporary data dir, free ports, the sim station)
and keeps, until ``--minutes`` are up:

- scripted episodes on the live station (start, let the weak scripted policy run a few seconds,
  set the outcome), one after another, into a collecting round;
- console clients: websocket connections to the viser console that read for a while and leave;
- teleop clients: ``/ws/teleop`` connections sending valid and invalid controller messages,
  and ``/ws/station`` connections reading the state, connecting and leaving;
- API polling: health, episodes, budget, training jobs and ``/metrics``;
- a fuzzer: malformed JSON, wrong types, lone surrogates, over-deep and over-size bodies.

Every 30 s it prints the server's RSS (and its children's), open file descriptors and threads
(``/proc``), and at the end RSS at the start, at minute 5 and at the end, with the growth from
minute 5 to the end (target < 10%), plus each client's counts of calls and refusals.

Usage: ``MUJOCO_GL=egl python bench/bench_soak.py [--minutes 20] [--episode-seconds 6]``
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import httpx

ADMIN = "soak-admin-token-0123456789"
SAMPLE_S = 30.0  # seconds between resource samples


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_stats(pid: int) -> dict[str, float]:
    """RSS (MiB) of the process and of its children, its open fds and threads, from /proc."""
    def rss(p: int) -> float:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        except OSError:
            pass
        return 0.0

    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            children += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return {"rss_mib": rss(pid), "children_rss_mib": sum(rss(c) for c in children),
            "fds": len(os.listdir(f"/proc/{pid}/fd")), "threads": len(os.listdir(f"/proc/{pid}/task"))}


class Api:
    """httpx against the server with a bearer token; counts answers by status class."""

    def __init__(self, base: str, token: str) -> None:
        self.client = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=30)
        self.counts: Counter[str] = Counter()

    def call(self, method: str, path: str, **kw):  # type: ignore[no-untyped-def]
        try:
            r = self.client.request(method, path, **kw)
        except httpx.HTTPError as exc:
            self.counts[f"error {type(exc).__name__}"] += 1
            return None
        self.counts[f"{r.status_code // 100}xx"] += 1
        return r


def start_server(tmp: Path, minutes: float, episode_s: float) -> tuple[subprocess.Popen, dict[str, str]]:
    env = {**os.environ, "RAC_DATA_DIR": str(tmp / "data"), "RAC_PORT": str(free_port()),
           "RAC_VISER_PORT": str(free_port()), "RAC_ADMIN_TOKEN": ADMIN, "RAC_HOST": "127.0.0.1",
           "RAC_MAX_EPISODE_S": str(max(episode_s * 4, 10))}
    env.pop("RAC_DATABASE_URL", None)
    proc = subprocess.Popen([sys.executable, "-c", "from rac_app.cli import app; app()", "serve"], env=env,
                            cwd=tmp, stdout=(tmp / "serve.log").open("w"), stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 180
    while True:
        if proc.poll() is not None:
            sys.exit(f"rac serve exited:\n{(tmp / 'serve.log').read_text()[-3000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{env['RAC_PORT']}/api/v1/health", timeout=2).status_code == 200:
                return proc, env
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            sys.exit("rac serve did not come up in 180 s")
        time.sleep(0.5)


def setup(admin: Api) -> dict[str, int | str]:
    """A task, an experiment with a big round 0... and round 1 collecting, an operator on sim-1."""
    task = admin.call("POST", "/tasks", json={"name": "soak", "subtasks": ["a", "b", "c"]}).json()
    exp = admin.call("POST", "/experiments", json={"name": "soak", "task_id": task["id"], "protocol": "rac",
                                                   "round_budget": 10_000_000, "num_rounds": 3}).json()
    rnd0 = admin.call("POST", f"/experiments/{exp['id']}/rounds", json={}).json()
    admin.call("POST", f"/rounds/{rnd0['id']}/close")
    rnd1 = admin.call("POST", f"/experiments/{exp['id']}/rounds", json={}).json()
    user = admin.call("POST", "/users", json={"name": "soak-operator", "role": "operator"}).json()
    token = admin.call("POST", f"/users/{user['id']}/tokens", json={"name": "soak"}).json()["token"]
    station = admin.call("GET", "/stations").json()["items"][0]
    admin.call("PUT", f"/stations/{station['id']}/operator", json={"user_id": user["id"]})
    return {"experiment": exp["id"], "round": rnd1["id"], "station": station["id"], "token": token}


def episodes(api: Api, ids: dict, stop: threading.Event, episode_s: float, done: Counter) -> None:
    sid = ids["station"]
    while not stop.is_set():
        r = api.call("POST", f"/stations/{sid}/episodes", json={"round_id": ids["round"], "mode": "intervention"})
        if r is None or r.status_code != 201:
            done["refused"] += 1
            stop.wait(2.0)
            continue
        stop.wait(episode_s)
        api.call("POST", f"/stations/{sid}/outcome", json={"outcome": random.choice(["success", "failure"])})
        deadline = time.monotonic() + 30
        while not stop.is_set() and time.monotonic() < deadline:  # the station files the episode
            state = api.call("GET", f"/stations/{sid}/state")
            if state is not None and state.status_code == 200 and state.json().get("episode_id") is None:
                break
            stop.wait(0.5)
        done["episodes"] += 1


def teleop_message(seq: int, bad: bool) -> str:
    pose = {"position": [0.4, 0.2, 0.3], "quaternion": [0, 0, 0, 1]}
    hand = {"pose": pose, "buttons": {"grip": False, "trigger": 0.0, "a_x": False, "b_y": False}}
    msg = {"type": "teleop", "seq": seq, "t_client": time.time(), "left": hand, "right": hand}
    if bad:
        choice = random.randrange(4)
        if choice == 0:
            return "{not json"
        if choice == 1:
            msg["seq"] = 2 ** 70
        elif choice == 2:
            msg["left"] = {**hand, "pose": {**pose, "position": [1e300, 0, 0]}}
        else:
            msg["type"] = "\ud800"
        return json.dumps(msg)
    return json.dumps(msg)


def websockets_clients(base_ws: str, console_ws: str, ids: dict, stop: threading.Event, done: Counter) -> None:
    from viser import __version__ as viser_version
    from websockets.sync.client import connect

    token, sid = ids["token"], ids["station"]
    protocols = ["rac.v1", f"rac.token.{token}"]  # the token in the handshake, not in a logged URL
    while not stop.is_set():
        kind = random.choice(["teleop", "station", "console"])
        try:
            if kind == "teleop":
                with connect(f"{base_ws}/ws/teleop/{sid}", subprotocols=protocols, open_timeout=10,
                             close_timeout=2) as ws:
                    for seq in range(random.randint(5, 60)):
                        ws.send(teleop_message(seq, bad=random.random() < 0.2))
                        ws.recv(timeout=10)
                        time.sleep(1 / 60)
            elif kind == "station":
                with connect(f"{base_ws}/ws/station/{sid}", subprotocols=protocols, open_timeout=10,
                             close_timeout=2) as ws:
                    for _ in range(random.randint(3, 20)):
                        ws.recv(timeout=10)
            else:
                with connect(console_ws, open_timeout=10, close_timeout=2, max_size=None,
                             subprotocols=[f"viser-v{viser_version}"]) as ws:  # as viser's page says who it is
                    end = time.monotonic() + random.uniform(1, 6)
                    while time.monotonic() < end:
                        try:
                            ws.recv(timeout=1)
                        except TimeoutError:
                            pass
            done[kind] += 1
        except Exception as exc:  # noqa: BLE001 - counted: the soak reports what failed, it does not stop
            code = getattr(getattr(exc, "rcvd", None), "code", None)  # a close frame's code, if one came
            done[f"{kind} {type(exc).__name__}" + (f" {code}" if code else "")] += 1
        stop.wait(random.uniform(0.2, 1.5))


def polling(api: Api, ids: dict, stop: threading.Event) -> None:
    paths = ["/health", "/episodes?limit=50", f"/rounds/{ids['round']}/budget", "/training-jobs",
             f"/experiments/{ids['experiment']}/rounds", f"/stations/{ids['station']}/state"]
    while not stop.is_set():
        for path in paths:
            api.call("GET", path)
        api.call("GET", str(api.client.base_url).rstrip("/").replace("/api/v1", "/metrics"))
        stop.wait(1.0)


def fuzz_bodies() -> list[tuple[str, bytes]]:
    deep = "[" * 200 + "]" * 200
    return [
        ("application/json", b"{not json"),
        ("application/json", b'{"name": "\\ud800", "subtasks": ["a"]}'),
        ("application/json", b'{"name": 5, "subtasks": "a"}'),
        ("application/json", json.dumps({"name": "x", "config": json.loads(deep)}).encode()),
        ("application/json", b'{"x": "' + b"a" * (1 << 20) + b'"}'),
        ("text/plain", b"\xff\xfe\x00garbage"),
        ("application/json", b'{"round_budget": false, "num_rounds": "3"}'),
    ]


def fuzzer(api: Api, ids: dict, stop: threading.Event) -> None:
    routes = ["/tasks", "/experiments", f"/experiments/{ids['experiment']}/rounds", "/training-jobs",
              "/users", f"/stations/{ids['station']}/events", f"/episodes/{10 ** 12}/exclude", "/stations"]
    bodies = fuzz_bodies()
    while not stop.is_set():
        ctype, body = random.choice(bodies)
        api.call("POST", random.choice(routes), content=body, headers={"Content-Type": ctype})
        api.call("GET", random.choice(["/episodes?limit=-1", "/episodes?offset=x", "/rounds/0", "/tasks/%F0"]))
        stop.wait(0.1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=20.0, help="how long the soak runs")
    parser.add_argument("--episode-seconds", type=float, default=6.0, help="how long each scripted episode runs")
    parser.add_argument("--ws-clients", type=int, default=3, help="websocket client threads")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="rac-soak-"))
    proc, env = start_server(tmp, args.minutes, args.episode_seconds)
    base = f"http://127.0.0.1:{env['RAC_PORT']}"
    admin = Api(f"{base}/api/v1", ADMIN)
    ids = setup(admin)
    operator, poller, fuzz = (Api(f"{base}/api/v1", ids["token"]), Api(f"{base}/api/v1", ADMIN),
                              Api(f"{base}/api/v1", ADMIN))
    stop, done = threading.Event(), Counter()
    threads = [threading.Thread(target=episodes, args=(operator, ids, stop, args.episode_seconds, done)),
               threading.Thread(target=polling, args=(poller, ids, stop)),
               threading.Thread(target=fuzzer, args=(fuzz, ids, stop))]
    threads += [threading.Thread(target=websockets_clients, args=(
        f"ws://127.0.0.1:{env['RAC_PORT']}", f"ws://127.0.0.1:{env['RAC_VISER_PORT']}", ids, stop, done))
        for _ in range(args.ws_clients)]
    started = time.monotonic()
    samples: list[tuple[float, dict[str, float]]] = [(0.0, proc_stats(proc.pid))]
    print(f"soak: {args.minutes:g} min, server pid {proc.pid}, data in {tmp}", flush=True)
    print(f"  t=   0.0 min  {json.dumps(samples[0][1])}", flush=True)
    for t in threads:
        t.start()
    try:
        while (elapsed := time.monotonic() - started) < args.minutes * 60:
            time.sleep(min(SAMPLE_S, args.minutes * 60 - elapsed))
            if proc.poll() is not None:
                sys.exit(f"rac serve died:\n{(tmp / 'serve.log').read_text()[-3000:]}")
            samples.append(((time.monotonic() - started) / 60, proc_stats(proc.pid)))
            print(f"  t={samples[-1][0]:6.1f} min  {json.dumps(samples[-1][1])}  {dict(done)}", flush=True)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=60)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    report(samples, done, {"operator": operator.counts, "polling": poller.counts, "fuzzer": fuzz.counts},
           (tmp / "serve.log").read_text(errors="replace"))


def server_log_findings(log: str) -> dict[str, int]:
    """What in ``rac serve``'s log says something went wrong: tracebacks, SQLite lock waits, 5xx answers."""
    lines = log.splitlines()
    return {"tracebacks": sum(line.startswith("Traceback") for line in lines),
            "database is locked": sum("database is locked" in line for line in lines),
            "5xx answers": sum(bool(re.search(r'HTTP/1\.[01]" 5\d\d', line)) for line in lines)}


def report(samples: list[tuple[float, dict[str, float]]], done: Counter, api_counts: dict[str, Counter],
           log: str) -> None:
    start, end = samples[0][1], samples[-1][1]
    at5 = min(samples, key=lambda s: abs(s[0] - 5.0))
    growth = (end["rss_mib"] - at5[1]["rss_mib"]) / at5[1]["rss_mib"] * 100 if at5[1]["rss_mib"] else float("nan")
    print("\nserver process    start    min %.1f      end" % at5[0])
    for key in ("rss_mib", "children_rss_mib", "fds", "threads"):
        print(f"  {key:<16} {start[key]:8.1f} {at5[1][key]:8.1f} {end[key]:8.1f}")
    print(f"RSS growth from minute {at5[0]:.1f} to the end ({samples[-1][0]:.1f} min): {growth:+.1f}% (target < 10%)")
    print(f"clients: {dict(done)}")
    for name, counts in api_counts.items():
        print(f"  {name}: {dict(counts)}")
    print(f"server log: {server_log_findings(log)}")


if __name__ == "__main__":
    main()
