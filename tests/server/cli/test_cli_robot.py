"""``rac robot check`` against the stand-in: both arms' state and the workspace, and nothing moves."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from server.cli import app

CONFIG = """
[arms.left]
ip = "10.0.0.1"
base_position = [0.0, 0.40, 0.0]

[arms.right]
ip = "10.0.0.2"
base_position = [0.0, -0.40, 0.0]

[arms.right.workspace]
low = [0.2, -0.2, 0.05]
high = [0.5, 0.2, 0.4]

[cameras.overhead]
device = "CLIP"
width = 64
height = 48
fps = 30
"""


@pytest.fixture
def config_file(tmp_path, monkeypatch):
    from rac_core.robot.xarm import XArmBackend

    def forbidden(*_a, **_k):
        raise AssertionError("rac robot check must not move the arms")

    monkeypatch.setattr(XArmBackend, "act", forbidden)
    monkeypatch.setattr(XArmBackend, "resume", forbidden)
    import cv2
    import numpy as np

    clip = tmp_path / "clip.avi"  # a recorded clip stands in for the camera's device node
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(90):
        writer.write(np.full((48, 64, 3), i, dtype=np.uint8))
    writer.release()
    path = tmp_path / "robot.toml"
    path.write_text(CONFIG.replace("CLIP", str(clip)))
    return path


def test_check_prints_both_arms_and_the_workspace(config_file):
    result = CliRunner().invoke(app, ["robot", "check", "--config", str(config_file), "--stand-in"])
    assert result.exit_code == 0, result.output
    assert "10.0.0.1" in result.output and "10.0.0.2" in result.output
    assert "beyond reach" in result.output
    assert "camera overhead" in result.output and "not calibrated" in result.output and "fps" in result.output


def test_a_camera_that_does_not_open_fails_the_check(config_file, tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text(config_file.read_text().replace("clip.avi", "missing.avi"))
    result = CliRunner().invoke(app, ["robot", "check", "--config", str(path), "--stand-in", "--json"])
    assert result.exit_code == 1
    report = json.loads(result.output.strip().splitlines()[-1])
    assert "cannot open" in report["cameras"]["overhead"]["error"]


def test_check_json_reports_state_and_reach(config_file):
    result = CliRunner().invoke(app, ["robot", "check", "--config", str(config_file), "--stand-in", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output.strip().splitlines()[-1])
    left, right = report["arms"]["left"], report["arms"]["right"]
    assert left["connected"] and right["connected"]
    assert left["state"] == 4  # stopped: check never enables motion
    assert len(left["joints"]) == 7 and 0.0 < left["gripper_opening"] <= 0.09
    assert left["workspace"]["corners_beyond_reach"] > 0  # the default box is larger than the reach sphere
    assert right["workspace"]["corners_beyond_reach"] == 0  # the small box lies inside it
    camera = report["cameras"]["overhead"]
    assert camera["error"] is None and 10 < camera["fps"] < 60 and camera["frame_age_ms"] < 100


def test_an_invalid_config_names_the_field(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(CONFIG.replace('ip = "10.0.0.2"', 'ip = ""').replace("CLIP", "clip.avi"))
    result = CliRunner().invoke(app, ["robot", "check", "--config", str(path), "--stand-in"])
    assert result.exit_code == 2
    assert "arms.right.ip" in result.output
