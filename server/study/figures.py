"""The study's figures as PNG (matplotlib, Agg backend), each drawn from numbers report.json holds.

``figure_data`` turns the report's rows into one dict per figure (what is plotted, nothing else);
``draw_figures`` draws them. Every figure is ``SIZE_PX`` pixels. An arm that lost is drawn like
one that won; a figure whose data is missing says so on its canvas.

- ``scaling``: success and mean progress against cumulative human frames, one line per arm with
  its 95% band (Wilson; Student t);
- ``profiles``: per round, the share of trials that completed at least k sub-tasks, per arm;
- ``composition``: recovery and correction frames per arm and round (stacked bars);
- ``rule2_ablation``: success of ``rac_rule2_only`` and ``hg_dagger`` per round, with intervals;
- ``recoveries_vs_success``: one point per evaluated checkpoint, the fitted line and its r;
- ``lengths``: each arm's rollout lengths at its last round, successful ones apart.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rac_core.sim.task import SUBTASKS

from server.study.config import ARMS, StudyConfig
from server.study.report import final_rows, recoveries_fit

DPI = 100
SIZE_IN = (8.0, 4.5)
SIZE_PX = (int(SIZE_IN[0] * DPI), int(SIZE_IN[1] * DPI))  # width, height of every PNG
NAMES = ("scaling", "profiles", "composition", "rule2_ablation", "recoveries_vs_success", "lengths")
LENGTH_BINS = 10
COLORS = {arm: f"C{i}" for i, arm in enumerate(ARMS)}  # one colour per arm in every figure


def _by_arm(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(r["arm"], []).append(r)
    return out


def _series(rows: list[dict[str, Any]], keys: tuple[str, ...]) -> dict[str, list]:
    return {k: [r[k] for r in rows] for k in keys}


def _length_histogram(config: StudyConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    last = final_rows(config, rows)
    lengths = [t["length"] for r in last.values() for t in r["trial_results"]]
    top = max(lengths, default=1)
    edges = [top * i / LENGTH_BINS for i in range(LENGTH_BINS + 1)]

    def count(values: list[int]) -> list[int]:
        bins = [0] * LENGTH_BINS
        for v in values:
            bins[min(int(v * LENGTH_BINS / top), LENGTH_BINS - 1) if top else 0] += 1
        return bins

    return {"edges": edges, "arms": {arm: {
        "all": count([t["length"] for t in r["trial_results"]]),
        "successful": count([t["length"] for t in r["trial_results"] if t["success"]])} for arm, r in last.items()}}


def figure_data(config: StudyConfig, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The numbers each figure plots (stored in report.json)."""
    arms = _by_arm(rows)
    scaling_keys = ("round", "human_frames", "success", "success_low", "success_high", "progress", "progress_low",
                    "progress_high")
    return {
        "scaling": {arm: _series(rs, scaling_keys) for arm, rs in arms.items()},
        "profiles": {str(k): {arm: [r["subtask_success"] for r in rs if r["round"] == k][0]
                              for arm, rs in arms.items() if any(r["round"] == k for r in rs)}
                     for k in range(config.rounds + 1)},
        "composition": {arm: _series([r for r in rs if r["round"] >= 1],
                                     ("round", "recovery_frames", "correction_frames")) for arm, rs in arms.items()},
        "rule2_ablation": {arm: _series(arms[arm], ("round", "human_frames", "success", "success_low",
                                                    "success_high")) for arm in ("hg_dagger", "rac_rule2_only")
                           if arm in arms},
        "recoveries_vs_success": recoveries_fit(rows),
        "lengths": _length_histogram(config, rows),
    }


def _empty(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in this study", ha="center", va="center", transform=ax.transAxes)


def _scaling(fig, data: dict[str, Any]) -> None:
    for ax, key, label in zip(fig.subplots(1, 2), ("success", "progress"), ("success rate", "mean sub-tasks done")):
        for arm, s in data.items():
            ax.plot(s["human_frames"], s[key], marker="o", label=arm, color=COLORS[arm])
            ax.fill_between(s["human_frames"], s[f"{key}_low"], s[f"{key}_high"], color=COLORS[arm], alpha=0.15)
        ax.set_xlabel("cumulative human frames")
        ax.set_ylabel(label)
    ax.legend(fontsize=8)
    fig.suptitle("Scaling with human frames (95% bands)")


def _profiles(fig, data: dict[str, Any]) -> None:
    axes = fig.subplots(1, len(data), sharey=True, squeeze=False)[0]
    ks = list(range(1, len(SUBTASKS) + 1))
    for ax, (k, arms) in zip(axes, data.items()):
        for arm, shares in arms.items():
            ax.plot(ks, shares, marker="o", label=arm, color=COLORS[arm])
        ax.set_title(f"round {k}")
        ax.set_ylim(-0.05, 1.05)
        ax.set_xticks(ks)
        ax.set_xlabel("sub-tasks completed >= k")
    axes[0].set_ylabel("share of trials")
    axes[-1].legend(fontsize=7)
    fig.suptitle("Performance profiles")


def _composition(fig, data: dict[str, Any]) -> None:
    ax = fig.subplots()
    labels, rec, cor = [], [], []
    for arm, s in data.items():
        for k, r, c in zip(s["round"], s["recovery_frames"], s["correction_frames"]):
            labels.append(f"{arm}\nr{k}")
            rec.append(r)
            cor.append(c)
    if not labels:
        return _empty(ax, "intervention rounds")
    ax.bar(labels, rec, label="recovery")
    ax.bar(labels, cor, bottom=rec, label="correction")
    ax.set_ylabel("human frames")
    ax.tick_params(axis="x", labelsize=7)
    ax.legend()
    fig.suptitle("Intervention composition per round")


def _rule2(fig, data: dict[str, Any]) -> None:
    ax = fig.subplots()
    if not data:
        return _empty(ax, "hg_dagger or rac_rule2_only arm")
    for arm, s in data.items():
        err = [[v - lo for v, lo in zip(s["success"], s["success_low"])],
               [hi - v for v, hi in zip(s["success"], s["success_high"])]]
        ax.errorbar(s["human_frames"], s["success"], yerr=err, marker="o", capsize=4, label=arm, color=COLORS[arm])
    ax.set_xlabel("cumulative human frames")
    ax.set_ylabel("success rate")
    ax.legend()
    fig.suptitle("Rule 2 alone against HG-DAgger (95% Wilson)")


def _scatter(fig, data: dict[str, Any]) -> None:
    ax = fig.subplots()
    for arm in dict.fromkeys(p["arm"] for p in data["points"]):
        pts = [p for p in data["points"] if p["arm"] == arm]
        ax.scatter([p["recoveries"] for p in pts], [p["success"] for p in pts], label=arm,
                   color=COLORS.get(arm, "k"))
    title = "Success against self-recoveries per rollout"
    if data["slope"] is not None:
        xs = [p["recoveries"] for p in data["points"]]
        x0, x1 = min(xs), max(xs)
        ax.plot([x0, x1], [data["intercept"] + data["slope"] * x for x in (x0, x1)], color="k", linestyle="--")
        title += f" (r = {data['r']:.2f})" if data["r"] is not None else " (r undefined: constant success)"
    else:
        title += " (too few distinct points for a fit)"
    ax.set_xlabel("self-recoveries per rollout")
    ax.set_ylabel("success rate")
    ax.legend(fontsize=8)
    fig.suptitle(title)


def _lengths(fig, data: dict[str, Any]) -> None:
    ax = fig.subplots()
    edges = data["edges"]
    width = (edges[1] - edges[0]) / (len(data["arms"]) + 1) if len(edges) > 1 else 1
    for i, (arm, h) in enumerate(data["arms"].items()):
        xs = [e + i * width for e in edges[:-1]]
        ax.bar(xs, h["all"], width=width, align="edge", alpha=0.35, color=COLORS[arm], label=f"{arm} (all)")
        ax.bar(xs, h["successful"], width=width, align="edge", color=COLORS[arm], label=f"{arm} (successful)")
    ax.set_xlabel("rollout length (frames)")
    ax.set_ylabel("rollouts")
    ax.legend(fontsize=7, ncol=2)
    fig.suptitle("Rollout lengths at each arm's last round")


DRAW = {"scaling": _scaling, "profiles": _profiles, "composition": _composition, "rule2_ablation": _rule2,
        "recoveries_vs_success": _scatter, "lengths": _lengths}


def draw_figures(data: dict[str, Any], out: Path) -> dict[str, str]:
    """Write one PNG per figure into ``out``; returns figure name -> file name."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    written = {}
    for name in NAMES:
        fig = Figure(figsize=SIZE_IN, dpi=DPI, layout="constrained")
        DRAW[name](fig, data[name])
        fig.savefig(Path(out) / f"{name}.png", dpi=DPI)  # no bbox_inches: every PNG is SIZE_PX
        written[name] = f"{name}.png"
    return written
