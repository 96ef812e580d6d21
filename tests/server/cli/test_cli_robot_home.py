"""``rac robot home`` on the stand-in: asks for --yes, then brings both arms to the config's pose."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from rac_core.robot import xarm
from rac_core.robot.config import HOME_JOINTS
from server.cli import app

HOME_LEFT = [0.2, -0.2, 0.0, 0.8, 0.0, 1.0, 0.0]
CONFIG = f"""
[arms.left]
ip = "10.0.0.1"
base_position = [0.0, 0.40, 0.0]
home_joints = {HOME_LEFT}
max_joint_speed = 1.0

[arms.right]
ip = "10.0.0.2"
base_position = [0.0, -0.40, 0.0]
"""


@pytest.fixture
def config_file(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(CONFIG)
    return path


@pytest.fixture
def arrived(monkeypatch):
    """Each arm's joints when the command let go of the arms (read from the stand-in just before)."""
    seen: dict[str, np.ndarray] = {}
    build = xarm.xarm_backend

    def recording(config, stand_in=False, **kw):
        backend = build(config, stand_in=stand_in, **kw)
        close = backend.close

        def close_after_reading():
            for arm, api in backend.apis.items():
                seen[arm] = np.asarray(api.get_servo_angle(is_radian=True)[1][:7])
            close()

        backend.close = close_after_reading
        return backend

    monkeypatch.setattr(xarm, "xarm_backend", recording)
    return seen


def test_home_without_yes_moves_nothing_and_says_what_it_would_do(config_file, arrived):
    result = CliRunner().invoke(app, ["robot", "home", "--config", str(config_file), "--stand-in"])
    assert result.exit_code == 1
    assert "nothing moved" in result.output and "--yes" in result.output
    assert "+11.5, -11.5, +0.0, +45.8" in result.output  # the left home pose, in degrees
    assert arrived == {}  # no connection was even opened


def test_home_with_yes_brings_both_arms_to_their_home_joints(config_file, arrived):
    result = CliRunner().invoke(app, ["robot", "home", "--config", str(config_file), "--stand-in", "--yes"])
    assert result.exit_code == 0, result.output
    assert "both arms home" in result.output
    assert np.abs(arrived["left"] - HOME_LEFT).max() < 0.02
    assert np.abs(arrived["right"] - HOME_JOINTS).max() < 0.02  # the right arm's default home


def test_a_home_pose_outside_the_joint_range_is_refused_naming_the_field(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(CONFIG.replace("home_joints = [0.2, -0.2", "home_joints = [0.2, -3.0"))
    result = CliRunner().invoke(app, ["robot", "home", "--config", str(path), "--stand-in", "--yes"])
    assert result.exit_code == 2
    assert "arms.left.home_joints" in result.output and "joint 2" in result.output
