"""Console benchmark: camera-to-browser latency, delivered fps per camera, control-loop lateness.

Runs the API, a sim station (three cameras) and the viser console in this process (the same
``webui.live.LiveStack`` the browser tests use), and a headless Debian Chromium signed in to the
console. Every published camera frame carries a 12-bit id painted into its top row; the page
decodes the id of each image it displays and notes the time, so the latency is measured from the
control tick that produced the frame (``Frame.t_wall``) to the image decoded in the browser,
on one machine's clock (loopback).

The control loop's lateness is measured over the same kind of episode three times: with no
browser, with the browser connected and receiving, and after it disconnected. Beside each window
a scheduler probe runs: a 60 Hz sleeper in a process of its own, on the same CPUs and at the
control thread's nice level. It shares no interpreter lock with anything, so lateness it sees
too comes from the machine (CPU time the browser takes), and lateness only the control loop
sees comes from inside the station's process.

On loopback the browser runs on the station's own two cores; an operator's browser runs on
another machine. ``--station-cpus 0 --browser-cpus 1`` stands one in for the other: this process
(and the render process it starts) on core 0, Chromium and Playwright's driver on core 1, so the
station keeps one core in all three windows and the browser's own CPU time is out of the picture.

Backpressure: ``--frames-in-flight N`` (N > 0) makes the console keep at most N camera frame sets
per client that the page has not taken in yet (a round trip through the page's message queue
tells), leaving newer frames out meanwhile (printed as "left out"). 0, the console's default, sends
at camera rate and relies on viser's coalescing of unsent image updates. ``--compare`` runs the
whole measurement twice, first with 0 and then with N, so both are measured under the same load.
The latency's p50 over the first and the second half of the window shows whether a queue grows.

The 3D view: viser's page applies the messages that touch its 3D scene inside its render loop
and renders on for a quarter second after each, so a 3D view that follows the robot keeps the
canvas rendering all the time, and camera images queued behind a scene update wait for the next
rendered frame. ``--view-3d`` picks the console's "3D view" mode (``live``: at the status rate,
``1 Hz``, ``paused``: camera and status updates are then GUI-only messages, which the page
applies at once); ``--compare-3d`` measures the three in turn under the same load. Each rendered
frame is read back to the compositor (``GLES2::ReadPixels`` in a Chromium trace) because
software compositing cannot share the WebGL buffer. The console turns off viser's shadow cascades
(nothing casts one) and image-based light; ``--viser-lighting`` measures with them, as before.

The browser: headless Chromium without a GPU renders viser's three.js canvas with SwiftShader in
its GPU process, which is where most of its CPU goes. Running as root it raises its browser and GPU
processes to nice -8, undoing a plain ``nice``; the wrapper drops CAP_SYS_NICE (``setpriv``) so
``--browser-nice`` holds (the nice levels are printed). ``--query '?fixedDpr=0.5'`` is viser's
client-side render scale: a quarter of the canvas pixels.

Usage: ``MUJOCO_GL=egl python bench/bench_console.py [--seconds 8] [--compare]``
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rac_core.arbitration import Event  # noqa: E402
from rac_core.vocabulary import EpisodeMode  # noqa: E402
from webui.console import CAMERAS, VIEW_3D_MODES, ConsoleConfig  # noqa: E402
from webui.live import LiveStack  # noqa: E402

BITS = 12  # frame-id bits painted per image
BLOCK = 8  # pixels per bit block
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]

PAGE_PROBE = """() => {
  window.__stamps = [];
  const canvas = document.createElement("canvas");
  const ctx = canvas.getContext("2d", {willReadFrequently: true});
  const decode = (img) => {
    canvas.width = img.naturalWidth; canvas.height = img.naturalHeight;
    ctx.drawImage(img, 0, 0);
    let id = 0;
    for (let b = 0; b < %(bits)d; b++) {
      const p = ctx.getImageData(b * %(block)d + %(half)d, %(half)d, 1, 1).data;
      if (p[0] > 128) id |= (1 << b);
    }
    return id;
  };
  // poll: whichever element shows a camera now, note each new image once it has decoded
  const last = ["", "", ""];
  setInterval(() => {
    const imgs = Array.from(document.querySelectorAll("img[src^='blob:']")).slice(0, 3);
    imgs.forEach((img, cam) => {
      if (img.src === last[cam] || !img.complete || img.naturalWidth === 0) return;
      last[cam] = img.src;
      try { window.__stamps.push([cam, decode(img), Date.now()]); } catch (e) { window.__stamps.push([cam, -1, Date.now()]); }
    });
  }, 4);
}""" % {"bits": BITS, "block": BLOCK, "half": BLOCK // 2}


class Stamper:
    """Paints the frame id into each published image and remembers when its tick ran."""

    def __init__(self) -> None:
        self.tick_time: dict[int, float] = {}
        self._lock = threading.Lock()

    def __call__(self, camera: str, image: np.ndarray, record) -> np.ndarray:
        if record is None:
            return image
        fid = record.frame_index % (1 << BITS)
        with self._lock:
            self.tick_time[fid] = record.t_wall
        out = np.array(image, copy=True)
        for b in range(BITS):
            out[0:BLOCK, b * BLOCK:(b + 1) * BLOCK] = 255 if (fid >> b) & 1 else 0
        return out


def percentile(values, q):
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


# A 60 Hz sleeper in a process of its own, on the station's CPUs at the control thread's nice
# level: the lateness the OS scheduler alone gives a thread like the control thread (no
# interpreter lock shared with anything), beside the control loop's own.
PROBE = """
import json, os, sys, time
nice, seconds, hz = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
try:
    os.setpriority(os.PRIO_PROCESS, 0, nice)
except OSError:
    pass
period, late = 1.0 / hz, []
t = time.perf_counter()
end = t + seconds
while t < end:
    t += period
    wait = t - time.perf_counter()
    if wait > 0:
        time.sleep(wait)
    late.append((time.perf_counter() - t) * 1000.0)
print(json.dumps(late))
"""


def run_episode_window(stack: LiveStack, seconds: float) -> tuple[list[float], list[float]]:
    """Start an episode; the lateness (ms) of its ticks during ``seconds`` and of the scheduler
    probe's over the same time; then abort it."""
    import json
    import subprocess

    service = stack.service
    while service.loop.snapshot().running:
        time.sleep(0.05)
    service.start_episode(stack.world.round_id, mode=EpisodeMode.INTERVENTION, operator_id=None)
    while service.loop.snapshot().phase != "policy":
        time.sleep(0.02)
    time.sleep(0.5)  # skip the episode's start (reset, first chunk)
    nice = os.getpriority(os.PRIO_PROCESS, service.loop._thread.native_id)
    probe = subprocess.Popen([sys.executable, "-c", PROBE, str(nice), str(seconds), str(service.loop.config.control_hz)],
                             stdout=subprocess.PIPE, text=True)
    service.loop.stats.late_ms.clear()  # the ticks of the measured seconds only
    time.sleep(seconds)
    late = list(service.loop.stats.late_ms)
    probe_late = json.loads(probe.communicate(timeout=30)[0] or "[]")
    try:
        service.request(Event.OPERATOR_ABORT)
    except Exception:  # it may have ended on its own
        pass
    return late, probe_late


def describe(name: str, late: list[float], base_p99: float | None = None) -> str:
    p50, p99 = percentile(late, 50), percentile(late, 99)
    over = sum(x > 2.0 for x in late)
    ratio = f"  ({p99 / base_p99:.2f}x the no-browser p99)" if base_p99 else ""
    return (f"{name:<28} ticks {len(late):5d}  late>2ms {over:5d}  p50 {p50:6.2f} ms  p99 {p99:7.2f} ms"
            f"  max {max(late) if late else float('nan'):7.2f} ms{ratio}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0, help="length of each measurement window (s)")
    parser.add_argument("--camera-size", type=int, default=224, help="camera image side (pixels)")
    parser.add_argument("--camera-view-hz", type=float, default=ConsoleConfig.camera_view_hz,
                        help="how often the console refreshes its camera views (Hz)")
    parser.add_argument("--status-hz", type=float, default=ConsoleConfig.status_hz, help="console status/3D rate (Hz)")
    parser.add_argument("--jpeg-quality", type=int, default=ConsoleConfig.jpeg_quality, help="camera JPEG quality")
    parser.add_argument("--frames-in-flight", type=int, default=ConsoleConfig.frames_in_flight,
                        help="frame sets a page may not have taken in yet (0: no backpressure, the old behaviour)")
    parser.add_argument("--compare", action="store_true",
                        help="measure twice: --frames-in-flight 0 first, then the configured value")
    parser.add_argument("--view-3d", default=ConsoleConfig.view_3d, choices=list(VIEW_3D_MODES),
                        help="the console's '3D view' mode: how often the 3D view follows the robot")
    parser.add_argument("--compare-3d", action="store_true",
                        help="measure each 3D view mode in turn (live, 1 Hz, paused)")
    parser.add_argument("--viser-lighting", action="store_true",
                        help="viser's own lighting (three shadow cascades, image-based light) as before 2026-12-12")
    parser.add_argument("--no-sign-in", action="store_true",
                        help="leave the browser on the sign-in form (isolates the browser's own CPU use)")
    parser.add_argument("--width", type=int, default=1200, help="browser viewport width (pixels)")
    parser.add_argument("--height", type=int, default=800, help="browser viewport height (pixels)")
    parser.add_argument("--browser-nice", type=int, default=19,
                        help="nice level of Chromium: on loopback the browser stands in for the operator's own "
                             "machine, so by default it only gets CPU the station does not need (0: compete)")
    parser.add_argument("--query", default="",
                        help="query string of the console page, e.g. '?fixedDpr=0.5' (viser's client-side render scale)")
    parser.add_argument("--switch-interval", type=float, default=None,
                        help="sys.setswitchinterval for this process (s; Python's default 0.005): how long the "
                             "control thread may wait for the GIL that the console's threads hold")
    parser.add_argument("--control-nice", type=int, default=None,
                        help="set the control thread's nice level after it started (e.g. 0: as before it asked for "
                             "StationConfig.control_nice)")
    parser.add_argument("--browser-cpus", default=None,
                        help="CPU list Chromium runs on (taskset -c), e.g. 1: with --station-cpus 0 the browser "
                             "stands in for one on the operator's own machine, and the station keeps its core either way")
    parser.add_argument("--station-cpus", default=None,
                        help="CPU list this process (station, console, API, renderer) runs on, e.g. 0")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    args = parser.parse_args()
    if args.station_cpus:
        os.sched_setaffinity(0, _cpu_list(args.station_cpus))  # threads and processes started later inherit it
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    flights = [0, args.frames_in_flight] if args.compare else [args.frames_in_flight]
    views = list(VIEW_3D_MODES) if args.compare_3d else [args.view_3d]
    for i, (frames_in_flight, view_3d) in enumerate((f, v) for f in flights for v in views):
        if i:
            print()
        measure(args, frames_in_flight, view_3d)


def measure(args: argparse.Namespace, frames_in_flight: int, view_3d: str) -> None:
    """One full measurement (no browser, browser connected, browser gone) with one console config."""
    from playwright.sync_api import sync_playwright

    stamper = Stamper()
    tmp = Path(tempfile.mkdtemp(prefix="bench-console-"))
    chromium = args.chromium
    if args.browser_nice or args.browser_cpus:
        # Chromium running as root raises its own browser and GPU processes to nice -8 (the GPU
        # process does the software WebGL and compositing here), so a plain `nice` is undone;
        # without CAP_SYS_NICE it cannot go below the nice level it was started with.
        drop = "setpriv --bounding-set -sys_nice --inh-caps -sys_nice " if shutil.which("setpriv") else ""
        chromium = str(tmp / "chromium-niced")
        pin = f"taskset -c {args.browser_cpus} " if args.browser_cpus else ""
        Path(chromium).write_text(f'#!/bin/sh\nexec {pin}{drop}nice -n {args.browser_nice} {args.chromium} "$@"\n')
        os.chmod(chromium, 0o755)
    config = ConsoleConfig(camera_view_hz=args.camera_view_hz, status_hz=args.status_hz, jpeg_quality=args.jpeg_quality,
                           frames_in_flight=frames_in_flight, view_3d=view_3d, viser_lighting=args.viser_lighting)
    stack = LiveStack(tmp / "data", camera_size=args.camera_size,
                      console_kwargs={"frame_hook": stamper, "config": config})
    stack.start()
    try:
        loop_tid = stack.service.loop._thread.native_id
        if args.control_nice is not None:
            deadline = time.monotonic() + 5
            while stack.service.loop.control_nice is None and time.monotonic() < deadline:
                time.sleep(0.01)  # let it ask first, then override
            os.setpriority(os.PRIO_PROCESS, loop_tid, args.control_nice)
        backpressure = (f"at most {frames_in_flight} frame set(s) in flight per page" if frames_in_flight
                        else "no backpressure (frames-in-flight 0)")
        lighting = "viser's lighting" if args.viser_lighting else "plain lighting"
        print(f"== 3D view {view_3d} ({lighting}), {backpressure}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print(f"browser nice {args.browser_nice}, viewport {args.width}x{args.height}{args.query}, "
              f"GIL switch interval {sys.getswitchinterval() * 1000:g} ms; "
              f"cameras {len(CAMERAS)} x {args.camera_size}x{args.camera_size}, control {stack.service.loop.config.control_hz:g} Hz, "
              f"console camera views {stack.console.config.camera_view_hz:g} Hz, JPEG quality {config.jpeg_quality}, "
              f"CPUs {os.cpu_count()} (station on {sorted(os.sched_getaffinity(0))}, browser on {args.browser_cpus or 'any'}), control thread nice {os.getpriority(os.PRIO_PROCESS, loop_tid)}")
        no_browser = run_episode_window(stack, args.seconds)

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": args.width, "height": args.height})
            page.goto(stack.console_url + args.query)
            field = page.locator("xpath=//label[normalize-space()='Token']/ancestor::*[.//input][1]//input").first
            field.wait_for(timeout=60_000)
            if not args.no_sign_in:
                field.fill(stack.world.operator_token)
                field.press("Enter")
                page.wait_for_timeout(300)
                page.get_by_role("button", name="Sign in").click(force=True)
                page.get_by_text("CLUTCH RELEASED").wait_for(timeout=60_000)
                page.wait_for_selector("img[src^='blob:']", timeout=60_000)
            page.evaluate(PAGE_PROBE)
            cdp = page.context.new_cdp_session(page)
            cdp.send("Performance.enable")
            metrics0 = _page_metrics(cdp)
            if args.browser_cpus:
                _pin_chromium_threads(_cpu_list(args.browser_cpus))
            print(f"Chromium processes' nice levels {_chromium_nice_levels()}")
            busy0 = dict(stack.console.busy_s)
            counts0 = _client_counts(stack)
            t0 = time.time()
            with_browser = run_episode_window(stack, args.seconds)
            t1 = time.time()
            busy = {k: stack.console.busy_s[k] - busy0[k] for k in busy0}
            counts = {k: v - counts0[k] for k, v in _client_counts(stack).items()}
            stamps = page.evaluate("window.__stamps")
            metrics = {k: v - metrics0.get(k, 0.0) for k, v in _page_metrics(cdp).items()}
            browser.close()
        after = run_episode_window(stack, args.seconds)
        load = os.getloadavg()
    finally:
        stack.stop()
        shutil.rmtree(tmp, ignore_errors=True)

    base = percentile(no_browser[0], 99)
    print("control loop lateness (and the scheduler probe's: a 60 Hz sleeper in its own process at the same nice level)")
    print(describe("no browser", no_browser[0]))
    print(describe("browser connected", with_browser[0], base))
    print(describe("after the browser left", after[0], base))
    probe_base = percentile(no_browser[1], 99)
    print(describe("  probe, no browser", no_browser[1]))
    print(describe("  probe, browser connected", with_browser[1], probe_base))
    print(describe("  probe, after it left", after[1], probe_base))

    print("console threads busy while the browser was connected: " + ", ".join(
        f"{k} {1000 * v / (t1 - t0):.0f} ms/s" for k, v in busy.items()))
    print("page main thread busy: " + ", ".join(
        f"{name} {1000 * metrics.get(key, 0.0) / (t1 - t0):.0f} ms/s" for name, key in PAGE_METRICS))
    print(f"frame sets sent {counts['sent']}, newer frames left out while the page caught up {counts['dropped']}, "
          f"round trips written off {counts['lost']}")
    print("camera -> browser (tick that produced the frame -> image decoded in the page)")
    window = [s for s in stamps if t0 * 1000 <= s[2] <= t1 * 1000]
    duration = t1 - t0
    for cam_index, cam in enumerate(CAMERAS):
        mine = [s for s in window if s[0] == cam_index]
        latencies = []
        for _, fid, t_ms in mine:
            t_tick = stamper.tick_time.get(fid)
            if t_tick is not None and 0 <= t_ms / 1000 - t_tick < 5:
                latencies.append(t_ms - t_tick * 1000)
        fps = len({fid for _, fid, _ in mine}) / duration
        half = len(latencies) // 2  # a queue that grows shows as a later half slower than the first
        print(f"{cam:<12} delivered {fps:5.1f} fps  latency p50 {percentile(latencies, 50):6.1f} ms  "
              f"p95 {percentile(latencies, 95):6.1f} ms  p99 {percentile(latencies, 99):6.1f} ms  "
              f"max {max(latencies) if latencies else float('nan'):6.1f} ms  (target < 100 ms, >= 15 fps)  "
              f"p50 first/second half {percentile(latencies[:half], 50):.0f}/{percentile(latencies[half:], 50):.0f} ms")
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in load)}")


PAGE_METRICS = (("tasks", "TaskDuration"), ("script", "ScriptDuration"), ("layout", "LayoutDuration"),
                ("style", "RecalcStyleDuration"))  # Chromium's Performance domain, seconds of main-thread time


def _page_metrics(cdp) -> dict[str, float]:
    """Chromium's cumulative page metrics (the Performance domain of the DevTools protocol)."""
    return {m["name"]: float(m["value"]) for m in cdp.send("Performance.getMetrics")["metrics"]}


def _cpu_list(text: str) -> set[int]:
    """``"0"``, ``"0,1"`` or ``"0-1"`` as a set of CPU numbers."""
    cpus: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        cpus.update(range(int(lo), int(hi or lo) + 1))
    return cpus


def _pin_chromium_threads(cpus: set[int]) -> None:
    """Put every thread of the running Chromium processes (and Playwright's node driver) on ``cpus``.

    ``taskset`` on the launcher is inherited, but SwiftShader's worker threads (in the GPU
    process) set their own affinity to every core when they start, so they are moved afterwards.
    """
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if Path(f"/proc/{pid}/comm").read_text().strip() not in ("chromium", "node", "node-MainThread"):
                continue
            for tid in os.listdir(f"/proc/{pid}/task"):
                os.sched_setaffinity(int(tid), cpus)
        except (OSError, ValueError):
            continue  # gone meanwhile


def _chromium_nice_levels() -> list[int]:
    """The distinct nice levels of the Chromium processes running now (from /proc)."""
    levels = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            if "chromium" not in Path(f"/proc/{pid}/cmdline").read_text():
                continue
            levels.add(int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16]))
        except (OSError, ValueError, IndexError):
            continue
    return sorted(levels)


def _client_counts(stack: LiveStack) -> dict[str, int]:
    views = stack.console.views()
    return {"sent": sum(v.images_sent for v in views), "dropped": sum(v.frames_dropped for v in views),
            "lost": sum(v.acks_lost for v in views)}


if __name__ == "__main__":
    main()
