"""The study report's milestone table: the arms' last-round milestone rates side by side, each
tested against the batched arm, as report.md shows them (the study's rows made up here; the run
test checks the rows against the DB)."""

from __future__ import annotations

from scipy import stats

from server.study import StudyConfig
from server.study.report import findings, milestone_table, render_markdown

CONFIG = StudyConfig.profile("quick")
TRIALS = 50


def _row(arm: str, k: int, milestones: dict[str, float]) -> dict:
    trials = [{"seed": i, "success": False, "progress": 0, "recoveries": 0, "length": 400} for i in range(TRIALS)]
    return {"arm": arm, "round": k, "checkpoint_id": 1, "evaluation_id": 1 + k, "human_frames": 1000 * (k + 1),
            "trials": TRIALS, "successes": 0, "success": 0.0, "success_low": 0.0, "success_high": 0.07,
            "progress": 0.0, "progress_low": 0.0, "progress_high": 0.0, "subtask_success": [0.0, 0.0, 0.0],
            "recovery_frames": 10, "correction_frames": 20, "corrections_per_recovery": 2.0, "interventions": 1,
            "self_recoveries_per_rollout": 0.0, "successful_length_mean": None, "milestones": milestones,
            "trial_results": trials}


def _rows() -> list[dict]:
    pi0 = {"socket_held": 0.9, "socket_at_assembly": 0.3, "cap_seated": 0.0}
    rows = [_row(arm, 0, pi0) for arm in CONFIG.arms]
    rows += [_row("batched", 1, {"socket_held": 0.98, "socket_at_assembly": 0.32, "cap_seated": 0.0})]
    for arm in ("hg_dagger", "rac_rule2_only", "rac"):
        rows += [_row(arm, 1, pi0), _row(arm, 2, {"socket_held": 0.92, "socket_at_assembly": 0.68, "cap_seated": 0.0})]
    return rows


def test_the_milestone_table_compares_each_arms_last_round_with_batched_on_counts():
    table = milestone_table(CONFIG, _rows())
    assert [m["milestone"] for m in table] == ["socket_held", "socket_at_assembly"]  # never reached: left out
    at_assembly = table[1]
    assert at_assembly["rates"] == {"batched": 0.32, "hg_dagger": 0.68, "rac_rule2_only": 0.68, "rac": 0.68}
    want = stats.fisher_exact([[34, 16], [16, 34]]).pvalue  # 0.68 and 0.32 of 50 trials
    assert at_assembly["p_vs_batched"] == {arm: want for arm in ("hg_dagger", "rac_rule2_only", "rac")}
    assert want < 0.05 and table[0]["p_vs_batched"]["rac"] > 0.05


def test_report_md_shows_the_milestones_apart_from_the_papers_findings():
    rows = _rows()
    text = render_markdown(CONFIG, rows, findings(CONFIG, rows), {})
    assert text.index("## Findings") < text.index("## Milestones") < text.index("## Figures")
    section = text.split("## Milestones")[1].split("## Figures")[0]
    line = next(line for line in section.splitlines() if line.startswith("| socket_at_assembly"))
    p = f"{stats.fisher_exact([[34, 16], [16, 34]]).pvalue:.3f}"
    assert line == f"| socket_at_assembly | 0.32 | 0.68 | 0.68 | 0.68 | {p} | {p} | {p} |"
    assert "cap_seated" not in section
