"""Free-form JSON objects (experiment, job and checkpoint configs, metrics): no key and no string at
any depth holds a NUL, and the OpenAPI schema says so at every depth (schemathesis ST202 had sent
``{"a": {"\\u0000": 1}}``, which the schema allowed and the server refused)."""

from __future__ import annotations

import re

import pytest

from server.api.schemas.common import NO_NUL_PATTERN
from tests.server.conftest import Api

NESTED = {"notes": {"arm": {"labels": ["left", "right"], "weights": {"x": 0.5, "y": -2}, "on": True,
                            "none": None, "émoji ✓": "naïve\ttext"}}}


def _bodies(world) -> dict[str, tuple[dict, str]]:
    """Per create route: a valid body without its free-form field, and that field's name."""
    exp = world.experiment()
    return {
        "/training-jobs": ({"experiment_id": exp}, "config"),
        "/experiments": ({"name": "nested", "task_id": world.task(), "protocol": "rac", "round_budget": 10,
                          "num_rounds": 1}, "config"),
        "/checkpoints": ({"experiment_id": exp, "path": "artifacts/nested.pt"}, "metrics"),
    }


def _schema(doc: dict, ref_or_schema: dict) -> dict:
    while "$ref" in ref_or_schema:
        ref_or_schema = doc["components"]["schemas"][ref_or_schema["$ref"].rsplit("/", 1)[-1]]
    return ref_or_schema


def test_the_schema_refuses_a_nul_in_keys_and_strings_at_every_depth(openapi_doc):
    doc = openapi_doc
    config = doc["components"]["schemas"]["ExperimentCreate"]["properties"]["config"]
    assert config["type"] == "object" and config["propertyNames"] == {"pattern": NO_NUL_PATTERN}
    value = _schema(doc, config["additionalProperties"])  # what a value may be, at any depth
    by_type = {option["type"]: option for option in value["anyOf"]}
    assert by_type["string"]["pattern"] == NO_NUL_PATTERN
    assert by_type["object"]["propertyNames"] == {"pattern": NO_NUL_PATTERN}
    assert _schema(doc, by_type["object"]["additionalProperties"]) is value  # the same rule one level down
    assert _schema(doc, by_type["array"]["items"]) is value
    # the published pattern, read as a client reads it, draws the line where the server does
    assert re.fullmatch(NO_NUL_PATTERN, "naïve\ttext ✓") and not re.fullmatch(NO_NUL_PATTERN, "a\x00b")
    # every free-form field of a request body publishes the rule
    schemas = doc["components"]["schemas"]
    for name, field in [("JobCreate", "config"), ("CheckpointCreate", "config"), ("CheckpointCreate", "metrics"),
                        ("ExperimentUpdate", "config")]:
        prop = schemas[name]["properties"][field]
        prop = next((o for o in prop.get("anyOf", []) if o.get("type") == "object"), prop)  # optional: X | None
        assert prop["propertyNames"] == {"pattern": NO_NUL_PATTERN}, name
        assert _schema(doc, prop["additionalProperties"]) is value, name


@pytest.mark.parametrize("route", ["/training-jobs", "/experiments", "/checkpoints"])
@pytest.mark.parametrize(("bad", "where"), [
    ({"notes": {"arm": {"a\u0000b": 1}}}, "the key 'a\\x00b' of notes.arm"),
    ({"notes": [{"\u0000": 1}]}, "the key '\\x00' of notes[0]"),
    ({"a\u0000": {"b": 1}}, "the key 'a\\x00'"),
    ({"notes": {"arm": ["ok", "a\u0000b"]}}, "notes.arm[1]"),
])
def test_a_nul_at_any_depth_is_refused_naming_where_and_nothing_is_made(supervisor: Api, world, route, bad, where):
    body, field = _bodies(world)[route]
    before = supervisor.get(route).json()["total"]
    r = supervisor.post(route, json={**body, field: bad})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", field]
    assert f"{where} holds a NUL character" in r.json()["message"], r.json()["message"]
    assert "\x00" not in r.text  # the answer names the NUL, it does not echo one raw
    assert supervisor.get(route).json()["total"] == before


def test_an_update_with_a_nested_nul_key_leaves_the_config_as_it_was(supervisor: Api, world):
    body, _ = _bodies(world)["/experiments"]
    created = supervisor.post("/experiments", json={**body, "config": NESTED})
    assert created.status_code == 201, created.text
    exp_id = created.json()["id"]
    r = supervisor.patch(f"/experiments/{exp_id}", json={"config": {"notes": {"x\u0000": 1}}})
    assert r.status_code == 422 and "the key 'x\\x00' of notes holds a NUL character" in r.json()["message"], r.text
    assert supervisor.get(f"/experiments/{exp_id}").json()["config"] == NESTED


@pytest.mark.parametrize("route", ["/training-jobs", "/experiments", "/checkpoints"])
def test_a_valid_nested_object_reads_back_as_sent(supervisor: Api, world, route):
    body, field = _bodies(world)[route]
    created = supervisor.post(route, json={**body, field: NESTED})
    assert created.status_code == 201, created.text
    assert created.json()[field] == NESTED
    assert supervisor.get(f"{route}/{created.json()['id']}").json()[field] == NESTED
