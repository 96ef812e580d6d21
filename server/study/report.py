"""The study's numbers: one row per arm and round from the DB, the paper's findings tested, ``report.md``.

Each row (arm x round) is its checkpoint's evaluation as the DB holds it: success with its 95%
Wilson interval and mean progress with its 95% Student-t interval (both from the stored summary,
computed by ``rac_core.evaluation``), sub-task success, and from the trials the self-recoveries
per rollout and the mean length of the successful rollouts; the round's human frames (cumulative,
D_0 included), recovery and correction frames and interventions come from its episodes and
segments. An arm's round 0 is the shared pi_0: its evaluation is pi_0's.

The findings compare arms at their last round, where every arm has spent the same K*B human frames
on top of D_0: success with Fisher's exact test, progress and successful-rollout length with
Welch's t-test, the recoveries-success relation with Pearson's r over every checkpoint. A finding
is "reproduced" or "not reproduced" only at p < 0.05, else "not significant"; every arm is shown.

Each row also holds its evaluation's milestone rates, and report.md tables them at the last round
against the batched arm (Fisher's test on counts): finer than the paper's measures, they show where
protocols differ while no checkpoint completes a sub-task. They are not one of the five findings.
"""

from __future__ import annotations

import math
from typing import Any

from rac_core.evaluation import wilson_interval
from rac_core.sim.task import SUBTASKS
from rac_core.vocabulary import EvaluationStatus
from storage.db import Database
from storage.repositories import checkpoints, evaluations

from server.study.config import StudyConfig

ALPHA = 0.05



def _budget_words(config: StudyConfig) -> str:
    """How much each round charged, in the report's words."""
    if config.round_budget is None:
        return ("what round 0's demos charged each (batched: one round of "
                f"{config.rounds} times that)")
    return f"{config.round_budget} human frames each (batched: one round of {config.rounds * config.round_budget})"

def evaluated_checkpoint(session, checkpoint_id: int) -> int:
    """The checkpoint whose evaluation a row shows: an arm's round 0 names pi_0's."""
    ckpt = checkpoints.get_checkpoint(session, checkpoint_id)
    return int(ckpt.metrics.get("shared_from_checkpoint", checkpoint_id))


def checkpoint_trials(session, checkpoint_id: int, config: StudyConfig) -> tuple[int, dict[str, Any], list[dict]]:
    """The study's complete evaluation of a checkpoint (the newest on the study's seeds): its id,
    stored summary and trials (``seed, success, progress, recoveries, length``, by seed)."""
    page = evaluations.list_evaluations(session, checkpoint_id=evaluated_checkpoint(session, checkpoint_id),
                                        status=EvaluationStatus.COMPLETE, limit=1000)
    mine = [e for e in page.items if e.seed == config.eval_seed and e.num_trials == config.trials]
    if not mine:
        raise LookupError(f"checkpoint {checkpoint_id} has no complete evaluation on the study's seeds")
    ev = evaluations.get_evaluation(session, mine[-1].id)
    trials = [{"seed": t.seed, "success": bool(t.success), "progress": int(t.progress),
               "recoveries": int(t.recoveries), "length": int(t.length)} for t in ev.trials]
    return ev.id, dict(ev.summary), trials


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def build_row(session, config: StudyConfig, step: dict[str, Any]) -> dict[str, Any]:
    """One table row from a finished step's record (its checkpoint, human frames, segment split)."""
    evaluation_id, summary, trials = checkpoint_trials(session, step["checkpoint_id"], config)
    wins = sum(t["success"] for t in trials)
    success = wilson_interval(wins, len(trials))
    rec, cor = step["recovery_frames"], step["correction_frames"]
    return {
        "arm": step["arm"], "round": step["round"], "checkpoint_id": step["checkpoint_id"],
        "evaluation_id": evaluation_id, "human_frames": step["human_frames"], "trials": len(trials),
        "successes": wins, "success": success.estimate, "success_low": success.low, "success_high": success.high,
        "progress": summary["progress_mean"], "progress_low": summary["progress_low"],
        "progress_high": summary["progress_high"],
        "subtask_success": [sum(t["progress"] > k for t in trials) / len(trials)
                            for k in range(len(SUBTASKS))],
        "recovery_frames": rec, "correction_frames": cor,
        "corrections_per_recovery": (cor / rec) if rec else None,
        "interventions": step["interventions"],
        "self_recoveries_per_rollout": _mean([t["recoveries"] for t in trials]),
        "successful_length_mean": _mean([t["length"] for t in trials if t["success"]]),
        "milestones": {name: m["rate"] for name, m in summary.get("milestones", {}).items()},
        "trial_results": trials,
    }


def build_rows(db: Database, config: StudyConfig, steps: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every row, in the order of the steps."""
    with db.session() as s:
        return [build_row(s, config, step) for step in steps]


def final_rows(config: StudyConfig, rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Each arm's last round (equal human frames across arms)."""
    return {r["arm"]: r for r in rows if r["round"] == config.last_round(r["arm"])}


def _p_value(p: float) -> float | None:
    return None if p is None or math.isnan(p) else float(p)


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Arm ``a`` against arm ``b`` at their last rounds: differences and two-sided p-values."""
    from scipy import stats

    ta, tb = a["trial_results"], b["trial_results"]
    table = [[a["successes"], len(ta) - a["successes"]], [b["successes"], len(tb) - b["successes"]]]
    out = {"a": a["arm"], "b": b["arm"], "success_diff": a["success"] - b["success"],
           "success_p": _p_value(stats.fisher_exact(table).pvalue),
           "progress_diff": a["progress"] - b["progress"], "progress_p": None,
           "successful_length_diff": None, "successful_length_p": None}
    pa, pb = [t["progress"] for t in ta], [t["progress"] for t in tb]
    if len(pa) > 1 and len(pb) > 1 and (len(set(pa)) > 1 or len(set(pb)) > 1):
        out["progress_p"] = _p_value(stats.ttest_ind(pa, pb, equal_var=False).pvalue)
    la, lb = ([t["length"] for t in ts if t["success"]] for ts in (ta, tb))
    if la and lb:
        out["successful_length_diff"] = sum(la) / len(la) - sum(lb) / len(lb)
        if len(la) > 1 and len(lb) > 1 and (len(set(la)) > 1 or len(set(lb)) > 1):
            out["successful_length_p"] = _p_value(stats.ttest_ind(la, lb, equal_var=False).pvalue)
    return out


def recoveries_fit(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success against self-recoveries per rollout over every evaluated checkpoint: line and r."""
    seen: dict[int, dict[str, Any]] = {}
    for r in rows:
        seen.setdefault(r["evaluation_id"], r)  # pi_0 once, not once per arm
    points = [{"arm": r["arm"] if r["round"] else "pi_0", "round": r["round"],
               "recoveries": r["self_recoveries_per_rollout"], "success": r["success"]} for r in seen.values()]
    xs, ys = [p["recoveries"] for p in points], [p["success"] for p in points]
    fit = {"points": points, "slope": None, "intercept": None, "r": None, "p": None}
    if len(points) >= 3 and len(set(xs)) > 1:
        import numpy as np
        from scipy import stats

        fit["slope"], fit["intercept"] = (float(v) for v in np.polyfit(xs, ys, 1))
        if len(set(ys)) > 1:
            res = stats.pearsonr(xs, ys)
            fit["r"], fit["p"] = float(res.statistic), _p_value(res.pvalue)
    return fit


def _verdict(diff: float | None, p: float | None, better_is_positive: bool = True) -> str:
    if diff is None or p is None:
        return "not testable"
    if p >= ALPHA:
        return f"not significant (p = {p:.3f})"
    won = diff > 0 if better_is_positive else diff < 0
    return f"{'reproduced' if won else 'not reproduced'} (p = {p:.3f})"


def findings(config: StudyConfig, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The paper's five findings, each with our numbers and a verdict."""
    last = final_rows(config, rows)
    out: list[dict[str, Any]] = []

    def pair(name: str, a: str, b: str, what: str, key: str) -> None:
        if a in last and b in last:
            c = compare(last[a], last[b])
            out.append({"finding": name, "comparison": c, "tested": key, "p": c[f"{key}_p"],
                        "verdict": _verdict(c[f"{key}_diff"], c[f"{key}_p"]), "measure": what})

    pair("RaC scales better than batched demos (success)", "rac", "batched", "success at equal human frames", "success")
    pair("RaC scales better than batched demos (progress)", "rac", "batched", "mean progress", "progress")
    ratios = {arm: [r["corrections_per_recovery"] for r in rows if r["arm"] == arm and r["round"] >= 1]
              for arm in ("rac", "hg_dagger") if arm in last}
    if ratios:
        rac_in = all(v is not None and 1.0 <= v <= 2.0 for v in ratios.get("rac", [None]))
        out.append({"finding": "RaC keeps recovery:correction between 1:1 and 1:2; HG-DAgger's falls",
                    "ratios": ratios, "measure": "corrections per recovery frame, per round (None: no recovery)",
                    "verdict": "descriptive: " + ("RaC within 1:1..1:2" if rac_in else "RaC outside 1:1..1:2")})
    pair("Rule 2 alone beats HG-DAgger at equal human frames", "rac_rule2_only", "hg_dagger", "success", "success")
    fit = recoveries_fit(rows)
    out.append({"finding": "Success grows with self-recoveries per rollout", "fit": {k: fit[k] for k in
                ("slope", "intercept", "r", "p")}, "p": fit["p"], "measure": "Pearson r over checkpoints",
                "verdict": _verdict(fit["r"], fit["p"])})
    pair("RaC's successful rollouts are longer", "rac", "hg_dagger", "mean successful rollout length",
         "successful_length")
    return out


def milestone_table(config: StudyConfig, rows: list[dict[str, Any]], baseline: str = "batched") -> list[dict[str, Any]]:
    """Each milestone some arm reached at its last round: every arm's rate there and, for every other
    arm, Fisher's two-sided p against ``baseline`` (counts are rate x trials).

    Finer than the paper's measures (success, sub-tasks): where no checkpoint completes a sub-task,
    the milestones are where the protocols can still differ. Not one of the paper's findings."""
    from scipy import stats

    last = final_rows(config, rows)
    names = list(dict.fromkeys(n for r in last.values() for n in r.get("milestones", {})))
    out = []
    for name in names:
        rates = {arm: r["milestones"].get(name, 0.0) for arm, r in last.items()}
        if not any(rates.values()):
            continue
        p: dict[str, float | None] = {}
        if baseline in last:
            base = last[baseline]
            hits_b = round(rates[baseline] * base["trials"])
            for arm, r in last.items():
                if arm != baseline:
                    hits = round(rates[arm] * r["trials"])
                    table = [[hits, r["trials"] - hits], [hits_b, base["trials"] - hits_b]]
                    p[arm] = _p_value(stats.fisher_exact(table).pvalue)
        out.append({"milestone": name, "rates": rates, "p_vs_" + baseline: p})
    return out


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "-" if v is None else format(v, fmt)


def ratio_text(row: dict[str, Any]) -> str:
    """The recovery:correction frame ratio as the paper writes it (1:x)."""
    rec, cor = row["recovery_frames"], row["correction_frames"]
    if rec == cor == 0:
        return "-"
    return f"0:{cor}" if rec == 0 else f"1:{cor / rec:.2f}"


TABLE_HEADER = ("| arm | round | human frames | success [95% Wilson] | progress [95% t] | sub-task success | "
                "recovery:correction | interventions | self-recoveries / rollout | mean successful length |")


def table_line(r: dict[str, Any]) -> str:
    """One row of the table, every number as report.json holds it (rounded for reading)."""
    sub = " / ".join(f"{v:.2f}" for v in r["subtask_success"])
    return (f"| {r['arm']} | {r['round']} | {r['human_frames']} | {r['success']:.2f} "
            f"[{r['success_low']:.2f}, {r['success_high']:.2f}] | {r['progress']:.2f} "
            f"[{r['progress_low']:.2f}, {r['progress_high']:.2f}] | {sub} | {ratio_text(r)} | {r['interventions']} | "
            f"{_num(r['self_recoveries_per_rollout'])} | {_num(r['successful_length_mean'], '.1f')} |")


def render_markdown(config: StudyConfig, rows: list[dict[str, Any]], found: list[dict[str, Any]],
                    figures: dict[str, str]) -> str:
    """``report.md``: the table, the findings with their verdicts, the figures."""
    lines = [
        f"# Study {config.name}", "",
        f"{config.demos} shared round-0 demos and one pi_0; {config.rounds} round(s) per arm of "
        f"{_budget_words(config)}; "
        f"every checkpoint evaluated on the same {config.trials} seeds from {config.eval_seed}. "
        "Intervals are 95% (success: Wilson; progress: Student t).", "",
        TABLE_HEADER, "|" + "---|" * TABLE_HEADER.count(" | ") + "---|",
        *[table_line(r) for r in rows], "", "## Findings (each arm at its last round: equal human frames)", "",
    ]
    for f in found:
        lines.append(f"- **{f['finding']}**: {f['verdict']}. {_finding_numbers(f)}")
    lines += _milestone_lines(config, rows)
    lines += ["", "## Figures", ""] + [f"![{name}]({path})" for name, path in figures.items()]
    return "\n".join(lines) + "\n"


def _finding_numbers(f: dict[str, Any]) -> str:
    if "comparison" in f:
        c = f["comparison"]
        return (f"{c['a']} - {c['b']}: success {c['success_diff']:+.2f} (p {_num(c['success_p'], '.3f')}), "
                f"progress {c['progress_diff']:+.2f} (p {_num(c['progress_p'], '.3f')}), successful length "
                f"{_num(c['successful_length_diff'], '+.1f')} (p {_num(c['successful_length_p'], '.3f')})")
    if "fit" in f:
        fit = f["fit"]
        return f"slope {_num(fit['slope'])}, r {_num(fit['r'])} (p {_num(fit['p'], '.3f')})"
    return "; ".join(f"{arm}: " + ", ".join(_num(v) for v in vs) for arm, vs in f["ratios"].items())


def _milestone_lines(config: StudyConfig, rows: list[dict[str, Any]]) -> list[str]:
    table = milestone_table(config, rows)
    if not table:
        return []
    arms = list(final_rows(config, rows))
    others = [a for a in arms if a != "batched"]
    head = "| milestone | " + " | ".join(arms) + "".join(f" | {a} vs batched, p" for a in others) + " |"
    lines = ["", "## Milestones at each arm's last round (finer than the paper's measures; Fisher's p)", "",
             head, "|" + "---|" * (head.count(" | ") + 1)]
    for m in table:
        p = m["p_vs_batched"]
        lines.append(f"| {m['milestone']} | " + " | ".join(f"{m['rates'][a]:.2f}" for a in arms)
                     + "".join(f" | {_num(p.get(a), '.3f')}" for a in others) + " |")
    return lines
