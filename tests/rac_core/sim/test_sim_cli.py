"""``rac sim expert`` and ``rac sim render``."""

from __future__ import annotations

import json

import cv2
import pytest
from typer.testing import CliRunner

from server.cli import app

runner = CliRunner()


def test_sim_expert_json_reports_episodes_and_aggregate() -> None:
    result = runner.invoke(app, ["sim", "expert", "--episodes", "2", "--seed", "10", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["episodes"] == 2 and out["seed"] == 10
    assert [e["seed"] for e in out["per_episode"]] == [10, 11]
    assert out["success_rate"] == 1.0
    assert all(e["progress"] == 3 and e["ticks"] > 0 for e in out["per_episode"])
    lo, hi = out["success_ci95"]
    assert 0.0 < lo < 1.0 and hi == 1.0


def test_sim_expert_table_output() -> None:
    result = runner.invoke(app, ["sim", "expert", "--episodes", "1", "--seed", "12", "--noise", "1.0",
                                 "--max-seconds", "5"])
    assert result.exit_code == 0, result.output
    # 5 simulated seconds are too few for the whole task: a time-limit failure, reported as such.
    assert "episode   0" in result.output and "time limit" in result.output
    assert "success 0/1" in result.output


def test_sim_expert_rejects_bad_options() -> None:
    result = runner.invoke(app, ["sim", "expert", "--episodes", "0"])
    assert result.exit_code != 0


@pytest.mark.slow
def test_sim_render_writes_a_strip_of_the_three_cameras(tmp_path) -> None:
    out = tmp_path / "strip.png"
    result = runner.invoke(app, ["sim", "render", "--seed", "0", "--out", str(out), "--moments", "3", "--size", "64"])
    assert result.exit_code == 0, result.output
    img = cv2.imread(str(out))
    assert img.shape == (3 * 64, 3 * 64, 3)
    assert img.std() > 10
