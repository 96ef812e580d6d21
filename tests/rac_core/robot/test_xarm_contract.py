"""The xArm backend against the real SDK: what ``XArmBackend`` calls exists in ``xarm-python-sdk``.

``rac_core/robot/xarm.py`` talks to ``xarm.wrapper.XArmAPI``, and the suite runs it on
``rac_core/robot/stand_in.py``, which copies the SDK's signatures, units and return codes. Nothing
else ties the stand-in to the SDK, so this test reads both against the installed SDK (the
``robot`` extra, which ``make test`` installs):

- every ``api.<name>`` the backend uses is an ``XArmAPI`` member of the same kind (property or
  method), and every call the backend writes binds to the SDK's signature and the stand-in's;
- each stand-in method keeps the SDK's parameter names, order and defaults;
- the stand-in returns what the SDK documents (``:return: code``, ``tuple((code, ...))``,
  ``True/False``), with the SDK's ``APIState`` codes and controller error/warning numbers.
"""

from __future__ import annotations

import ast
import inspect
import re
from importlib.metadata import version
from pathlib import Path

import pytest

from rac_core.robot import stand_in
from rac_core.robot.stand_in import StandInXArmAPI, stand_in_factory
from rac_core.robot.xarm import _sdk_import

with _sdk_import():  # the SDK prints its version on import
    xarm_wrapper = pytest.importorskip("xarm.wrapper", reason="the robot extra (xarm-python-sdk) is not installed")
    from xarm.core.config.x_code import ControllerErrorCodeMap, ControllerWarnCodeMap
    from xarm.x3.code import APIState

XArmAPI = xarm_wrapper.XArmAPI
BACKEND = Path(inspect.getfile(stand_in)).with_name("xarm.py")


def backend_uses() -> tuple[set[str], list[tuple[str, int, set[str], int]]]:
    """The ``api.<name>`` members ``xarm.py`` reads, and each call ``api.<name>(...)``: (name,
    positional arguments, keyword names, line)."""
    tree = ast.parse(BACKEND.read_text())
    names, calls = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "api":
            names.add(node.attr)
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and isinstance(node.func.value, ast.Name) and node.func.value.id == "api"):
            assert not any(isinstance(a, ast.Starred) for a in node.args), f"xarm.py:{node.lineno}: *args"
            calls.append((node.func.attr, len(node.args), {k.arg for k in node.keywords}, node.lineno))
    return names, calls


NAMES, CALLS = backend_uses()


def _is_property(cls: type, name: str) -> bool:
    return isinstance(inspect.getattr_static(cls, name), property)


def _params(fn) -> list[inspect.Parameter]:
    return [p for p in inspect.signature(fn).parameters.values() if p.name != "self"]


def test_the_scan_finds_what_the_backend_drives():
    assert {"connected", "error_code", "set_servo_cartesian_aa", "get_position_aa", "set_gripper_position",
            "register_connect_changed_callback", "set_state"} <= NAMES
    assert len(CALLS) > 20


def test_the_installed_sdk_is_the_one_the_stand_in_copies():
    assert version("xarm-python-sdk") == stand_in.SDK_VERSION


@pytest.mark.parametrize("name", sorted(NAMES))
def test_every_member_the_backend_uses_exists_in_the_sdk_and_the_stand_in(name):
    assert hasattr(XArmAPI, name), f"XArmAPI {stand_in.SDK_VERSION} has no {name!r}"
    assert hasattr(StandInXArmAPI, name), f"the stand-in lacks {name!r}"
    assert _is_property(StandInXArmAPI, name) == _is_property(XArmAPI, name), \
        f"{name}: a property on one side, a method on the other"


@pytest.mark.parametrize("name,positional,keywords,line", CALLS, ids=[f"{c[0]}@{c[3]}" for c in CALLS])
def test_every_call_the_backend_writes_binds_to_both_signatures(name, positional, keywords, line):
    for cls in (XArmAPI, StandInXArmAPI):
        signature = inspect.signature(getattr(cls, name))
        try:
            signature.bind(None, *[object()] * positional, **dict.fromkeys(keywords, object()))
        except TypeError as exc:
            pytest.fail(f"xarm.py:{line} calls {name} with {positional} positional and {sorted(keywords)}: "
                        f"{cls.__name__}{signature} refuses it ({exc})")


def test_the_backend_opens_the_sdk_in_radians():
    sdk = inspect.signature(XArmAPI.__init__)
    sdk.bind(None, "192.168.1.10", is_radian=True)  # how sdk_api_factory opens a connection
    ours = _params(StandInXArmAPI.__init__)
    assert ours[0].name == "port" and {"is_radian", "do_not_open"} <= {p.name for p in ours}
    assert {p.name: p.default for p in _params(XArmAPI.__init__)}["do_not_open"] is False


@pytest.mark.parametrize("name", sorted(n for n in NAMES if not _is_property(XArmAPI, n)))
def test_the_stand_in_keeps_the_sdk_parameter_names_order_and_defaults(name):
    sdk = {p.name: p for p in _params(getattr(XArmAPI, name))}
    ours = _params(getattr(StandInXArmAPI, name))
    named = [p for p in ours if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
    assert [p.name for p in named] == [n for n in sdk if n in {p.name for p in named}], "order differs"
    for p in named:
        assert p.name in sdk, f"{name}: the SDK has no parameter {p.name!r}"
        assert p.default == sdk[p.name].default, f"{name}({p.name}): default {p.default!r} != {sdk[p.name].default!r}"
    required = [n for n, p in sdk.items() if p.default is p.empty and p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)]
    assert all(n in {p.name for p in named} for n in required), f"{name}: the SDK requires {required}"
    if any(p.kind == p.VAR_KEYWORD for p in sdk.values()) or len(named) < len(sdk):
        # what the stand-in leaves out it must still take, as the SDK does
        assert any(p.kind == p.VAR_KEYWORD for p in ours) or set(sdk) <= {p.name for p in named}, \
            f"{name}: the SDK takes {sorted(set(sdk) - {p.name for p in named})}, the stand-in refuses them"


def documented_return(name: str) -> str:
    """What the SDK's docstring says a method returns: code, tuple, bool or none."""
    doc = inspect.getdoc(getattr(XArmAPI, name)) or ""
    found = re.search(r":return:\s*(.+)", doc)
    if found is None:
        return "none"
    text = found.group(1).strip()
    if text.startswith("tuple(("):
        return "tuple"
    if text.startswith("True/False"):
        return "bool"
    assert text.startswith("code"), f"{name}: undocumented return {text!r}"
    return "code"


@pytest.fixture
def arm():
    rig, factory = stand_in_factory({"left": "10.0.0.1", "right": "10.0.0.2"})
    try:
        yield factory("10.0.0.1")
    finally:
        rig.close()


# a call per documented kind, on a connected stand-in, and what the SDK says it returns
SAMPLE_CALLS = {
    "clean_error": (), "clean_warn": (), "motion_enable": (True,), "set_mode": (1,), "set_state": (0,),
    "set_tcp_maxacc": (5000.0,), "set_collision_sensitivity": (3,), "set_reduced_mode": (False,),
    "set_reduced_max_tcp_speed": (500.0,), "set_gripper_mode": (0,), "set_gripper_enable": (True,),
    "set_gripper_speed": (2000.0,), "set_gripper_position": (850.0,), "get_position_aa": (),
    "get_servo_angle": (), "get_gripper_position": (), "get_err_warn_code": (), "get_joint_states": (),
    "register_state_changed_callback": (lambda _data: None,),
}


def test_the_stand_in_returns_what_the_sdk_documents(arm):
    checked = []
    for name in sorted(set(SAMPLE_CALLS) | {n for n in NAMES if not _is_property(XArmAPI, n)}):
        if name not in SAMPLE_CALLS:
            continue  # connect, disconnect, moves: their arguments need a scene; the annotation check below
        kind = documented_return(name)
        got = getattr(arm, name)(*SAMPLE_CALLS[name])
        if kind == "code":
            assert type(got) is int and got in (APIState.NORMAL, APIState.HAS_ERROR, APIState.HAS_WARN), (name, got)
        elif kind == "tuple":
            assert isinstance(got, tuple) and len(got) == 2 and got[0] == APIState.NORMAL, (name, got)
        elif kind == "bool":
            assert got is True, (name, got)
        checked.append(name)
    assert len(checked) >= 15
    pose = arm.get_position_aa(is_radian=True)[1]
    assert len(pose) == 6 and len(arm.get_servo_angle(is_radian=True)[1]) == 7  # [x, y, z, rx, ry, rz]; 7 joints
    assert 0.0 <= arm.get_gripper_position()[1] <= 850.0  # pulses


@pytest.mark.parametrize("name", sorted(n for n in NAMES if not _is_property(XArmAPI, n)))
def test_the_stand_in_annotations_say_what_the_sdk_documents(name):
    annotation = str(inspect.signature(getattr(StandInXArmAPI, name)).return_annotation)
    expected = {"code": "int", "bool": "bool", "none": "None"}.get(documented_return(name))
    if expected is None:
        assert annotation.startswith("tuple[int,"), (name, annotation)
    else:
        assert annotation == expected, (name, annotation)


def test_not_connected_and_fault_codes_are_the_sdks(arm):
    assert (stand_in.NOT_CONNECTED, stand_in.OK, stand_in.HAS_ERROR, stand_in.HAS_WARN) == (
        APIState.NOT_CONNECTED, APIState.NORMAL, APIState.HAS_ERROR, APIState.HAS_WARN)
    assert "Emergency" in ControllerErrorCodeMap[stand_in.E_EMERGENCY_STOP]["en"]["title"]
    assert "Exceed Limit" in ControllerErrorCodeMap[stand_in.E_JOINT_LIMIT]["en"]["title"]
    assert "cache is full" in ControllerWarnCodeMap[stand_in.W_CACHE_FULL]["en"]["title"]
    arm.disconnect()
    assert arm.set_state(0) == APIState.NOT_CONNECTED
    assert arm.get_position_aa(is_radian=True)[0] == APIState.NOT_CONNECTED
