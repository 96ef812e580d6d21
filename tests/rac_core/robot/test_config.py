"""The robot config: a lab's TOML file loads, and every mistake is reported by its field's path."""

from __future__ import annotations

import pytest

from rac_core.robot.config import RobotConfigError, load_robot_config

GOOD = """
control_hz = 60

[arms.left]
ip = "192.168.1.208"
base_position = [0.0, 0.40, 0.0]
collision_sensitivity = 4

[arms.left.gripper]
open_position = 850
closed_position = 0

[arms.right]
ip = "192.168.1.209"
base_position = [0.0, -0.40, 0.0]

[arms.right.workspace]
low = [0.1, -0.5, 0.02]
high = [0.6, 0.5, 0.5]

[cameras.overhead]
device = "/dev/video0"
width = 640
height = 480
fps = 30
intrinsics = { fx = 600.0, fy = 600.0, cx = 320.0, cy = 240.0 }
extrinsics = [[1, 0, 0, 0.3], [0, -1, 0, 0], [0, 0, -1, 1.2], [0, 0, 0, 1]]

[cameras.left_wrist]
kind = "realsense"
serial = "123456789"
mount = "left"
"""


def write(tmp_path, text: str):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    return path


def test_a_lab_config_loads_with_its_values(tmp_path):
    cfg = load_robot_config(write(tmp_path, GOOD))
    assert cfg.arm("left").ip == "192.168.1.208"
    assert cfg.arm("right").workspace.high == (0.6, 0.5, 0.5)
    assert cfg.arm("left").collision_sensitivity == 4
    assert cfg.cameras["overhead"].camera_intrinsics().fx == 600.0
    assert cfg.cameras["left_wrist"].serial == "123456789"


def test_the_file_is_found_through_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("RAC_ROBOT_CONFIG", str(write(tmp_path, GOOD)))
    assert load_robot_config().arm("right").ip == "192.168.1.209"


@pytest.mark.parametrize(
    ("old", "new", "field"),
    [
        ('ip = "192.168.1.209"', 'ip = ""', "arms.right.ip"),
        ("collision_sensitivity = 4", "collision_sensitivity = 9", "arms.left.collision_sensitivity"),
        ("fps = 30", "fps = 0", "cameras.overhead.fps"),
        ("low = [0.1, -0.5, 0.02]", "low = [0.7, -0.5, 0.02]", "arms.right.workspace"),
        ('serial = "123456789"', "", "cameras.left_wrist"),
        ("[0, 0, -1, 1.2]", "[0, 0, -2, 1.2]", "cameras.overhead"),
        ("[cameras.left_wrist]", "[cameras.side]", "cameras"),
        ("control_hz = 60", "control_hz = 60\ncontrol_rate = 60", "control_rate"),
    ],
)
def test_an_invalid_field_is_named_in_the_error(tmp_path, old, new, field):
    assert old in GOOD
    with pytest.raises(RobotConfigError) as err:
        load_robot_config(write(tmp_path, GOOD.replace(old, new)))
    assert field in str(err.value)
    assert any(f.startswith(field) or field.startswith(f) for f in err.value.context["fields"])


def test_a_missing_arm_is_named(tmp_path):
    text = GOOD.split("[arms.right]")[0] + "\n[cameras.overhead]\ndevice = 0\n"
    with pytest.raises(RobotConfigError, match="arms.right"):
        load_robot_config(write(tmp_path, text))


def test_a_missing_file_and_bad_toml_say_so(tmp_path, monkeypatch):
    with pytest.raises(RobotConfigError, match="does not exist"):
        load_robot_config(tmp_path / "nope.toml")
    with pytest.raises(RobotConfigError, match="not valid TOML"):
        load_robot_config(write(tmp_path, "arms = [[["))
    monkeypatch.delenv("RAC_ROBOT_CONFIG", raising=False)
    with pytest.raises(RobotConfigError, match="RAC_ROBOT_CONFIG"):
        load_robot_config()
