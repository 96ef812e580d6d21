"""The supervisor page's line chart (server/api/static/supervisor.js) on one evaluated round, drawn
in node on a canvas that records its calls: the server's axis labels, and the interval as a whisker."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from server.training.curves import curve_axis

SCRIPT = Path(__file__).resolve().parents[3] / "server" / "api" / "static" / "supervisor.js"

# the page's own drawing functions, taken from its script, on a canvas whose context records calls
HARNESS = r"""
const src = require("fs").readFileSync(process.argv[1], "utf8");
function grab(name) {
  const i = src.indexOf(`function ${name}(`);
  let depth = 0;
  for (let k = src.indexOf(") {", i) + 2; k < src.length; k++) {
    if (src[k] === "{") depth++;
    if (src[k] === "}" && --depth === 0) return src.slice(i, k + 1);
  }
}
const calls = [];
const ctx = new Proxy({}, {
  get: (t, p) => (p in t ? t[p] : (...a) => { calls.push([p, ...a]); return p === "measureText" ? { width: 10 } : undefined; }),
  set: (t, p, v) => { t[p] = v; return true; },
});
global.window = { devicePixelRatio: 1 };
eval(["setup", "niceTicks", "logTicks", "axes", "legend", "fmt", "lineChart"].map(grab).join("\n")
     + "\nconst colour = () => '#1f77b4'; global.lineChart = lineChart;");
const spec = JSON.parse(process.argv[2]);
lineChart({ clientWidth: 600, clientHeight: 300, getContext: () => ctx }, spec);
console.log(JSON.stringify(calls));
"""


def _draw(spec: dict) -> list[list]:
    done = subprocess.run(["node", "-e", HARNESS, str(SCRIPT), json.dumps(spec)], capture_output=True, text=True,
                          timeout=60, check=True)
    return json.loads(done.stdout)


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_one_evaluated_round_reads_on_the_servers_axis_with_its_interval_drawn():
    axis = curve_axis([4600])
    spec = {"title": "Success rate", "xLabel": "cumulative human frames", "yLabel": "success rate", "yMin": 0,
            "yMax": 1, "xAxis": {"lo": axis.lo, "hi": axis.hi, "ticks": [list(t) for t in axis.ticks]},
            "series": [{"label": "exp", "points": [{"x": 4600, "y": 0.0, "lo": 0.0, "hi": 0.28, "tag": "r0"}]}]}
    calls = _draw(spec)
    texts = [c[1] for c in calls if c[0] == "fillText"]
    assert [t for t in texts if t in {label for _, label in axis.ticks}][-6:] == ["0", "1k", "2k", "3k", "4k", "5k"]
    assert "4.6k" not in texts
    # plot area: x from 64 to 584 px, y from 256 (0) up to 28 (1)
    x = 64 + 4600 / 5000 * 520
    vertical = [(round(a[2]), round(b[2])) for a, b in zip(calls, calls[1:])
                if a[0] == "moveTo" and b[0] == "lineTo" and abs(a[1] - x) < 1 and abs(b[1] - x) < 1]
    assert (256, 192) in vertical, vertical  # the whisker from 0 to 0.28 (256 - 0.28 * 228 px)
