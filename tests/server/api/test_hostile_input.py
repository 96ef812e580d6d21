"""Hostile request bodies cannot hurt the server: unencodable text, oversized and chunked bodies,
deep or huge free-form configs, and values of the wrong JSON type all get a clear 4xx in the
usual error shape, naming the field, and change nothing."""

from __future__ import annotations

import copy
import json
import re
import shutil
import socket
import subprocess
import threading
import time
import unicodedata
from collections.abc import AsyncIterator, Iterator

import httpx
import pytest
import uvicorn

from server.api.app import create_app
from server.api.schemas.common import MAX_JSON_CHARS, MAX_JSON_DEPTH
from server.api.schemas.episodes import EpisodeExclude
from server.api.schemas.tasks import TaskCreate
from server.settings import Settings
from tests.server.conftest import ADMIN_TOKEN, API, Api, make_settings
from tests.waiting import wait_until

AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
MIB = 1024 * 1024


def _resolve(doc: dict, schema: dict) -> dict:
    while "$ref" in schema:
        schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    if "anyOf" in schema:  # optional bodies: Model | None
        schema = next(_resolve(doc, s) for s in schema["anyOf"] if s.get("type") != "null")
    return schema


def body_operations(doc: dict) -> list[tuple[str, str, dict, dict]]:
    """``(method, path with ids filled in, example body, body schema)`` of every operation that takes
    a JSON body, from the app's own OpenAPI document ``doc``."""
    out = []
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            if "requestBody" not in op:
                continue
            schema = _resolve(doc, op["requestBody"]["content"]["application/json"]["schema"])
            example = next(e for e in schema["examples"] if e) if any(schema["examples"]) else {}
            filled = path
            for p in op.get("parameters", []):
                if p["in"] == "path":
                    filled = filled.replace("{" + p["name"] + "}", "1")
            out.append((method.upper(), filled.removeprefix(API), example, schema))
    return out


def _send(api: Api, method: str, path: str, body: bytes | str, **headers: str) -> httpx.Response:
    return api.request(method, path, content=body, headers={"Content-Type": "application/json", **headers})


def _counts(api: Api) -> dict[str, int]:
    """How many of each resource exist (what a write would change)."""
    return {r: api.get(f"/{r}").json()["total"] for r in ("tasks", "experiments", "training-jobs", "users", "stations")}


# -- unencodable text ----------------------------------------------------------------------------


def test_a_lone_surrogate_gets_a_422_naming_the_field_on_every_route_with_a_body(openapi_doc, admin, world):
    world.episode()  # ids 1 exist for most resources, so a body that passed would reach the route
    operations = body_operations(openapi_doc)
    assert len(operations) >= 15, [op[:2] for op in operations]
    before = _counts(admin)
    for method, path, example, schema in operations:
        field = next(iter(example), None) or next(iter(schema.get("properties", {})))
        body = {**example, field: "shirt\ud800"}
        r = _send(admin, method, path, json.dumps(body))  # json.dumps writes it as the escape \ud800
        where = f"{method} {path} {field}"
        assert r.status_code == 422, f"{where}: {r.status_code} {r.text[:300]}"
        assert r.headers["content-type"] == "application/json", where
        answer = r.json()
        assert answer["error"] == "ValidationError" and f"body.{field}" in answer["message"], where
        assert answer["detail"][0]["loc"] == ["body", field], where
        assert answer["detail"][0]["input"] == "shirt\\ud800", where  # echoed as its escape, readable
    assert _counts(admin) == before


@pytest.mark.parametrize(
    ("raw", "loc"),
    [
        (b'{"name": "t", "subtasks": ["a", "b\\udfff"]}', ["body", "subtasks", 1]),
        (b'{"name": "t\xed\xa0\x80", "subtasks": ["a"]}', ["body", "name"]),  # the raw bytes of one
        (b'{"name": "t", "subtasks": ["a"], "\\ud800": 1}', ["body", "\\ud800"]),  # in a key
    ],
    ids=["in-a-list", "raw-bytes", "in-a-key"],
)
def test_surrogates_anywhere_in_a_body_are_located(supervisor, raw, loc):
    r = _send(supervisor, "POST", "/tasks", raw)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == loc, r.text
    assert supervisor.get("/tasks").json()["total"] == 0


def test_a_surrogate_pair_is_a_real_character_and_is_stored(supervisor):
    r = _send(supervisor, "POST", "/tasks", b'{"name": "shirt \\ud83d\\udc55", "subtasks": ["hang"]}')
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "shirt \U0001f455"


def test_a_surrogate_in_a_config_field_is_refused_before_it_reaches_the_database(supervisor, world):
    exp = world.experiment()
    r = _send(supervisor, "POST", "/training-jobs",
              json.dumps({"experiment_id": exp, "config": {"optim": {"name\ud800": "adamw"}}}))
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "config", "optim", "name\\ud800"]
    assert supervisor.get("/training-jobs").json()["total"] == 0


# -- media type and encoding ----------------------------------------------------------------------

TASK = {"name": "sorted", "subtasks": ["a", "b"]}


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", "application/xml"])
def test_a_body_that_is_not_json_gets_415_naming_its_type(supervisor, content_type):
    r = _send(supervisor, "POST", "/tasks", json.dumps(TASK), **{"Content-Type": content_type})
    assert r.status_code == 415, r.text
    assert r.json()["error"] == "UnsupportedMediaType" and content_type in r.json()["message"]
    assert supervisor.get("/tasks").json()["total"] == 0


@pytest.mark.parametrize(("body", "content_type", "says"), [
    (json.dumps(TASK).encode("utf-16"), "application/json", "UTF-16"),  # with its BOM
    (json.dumps(TASK).encode("utf-16-le"), "application/json", "UTF-16-LE"),
    (json.dumps(TASK).encode("utf-32-be"), "application/json", "UTF-32-BE"),
    (b"\xef\xbb\xbf" + json.dumps(TASK).encode(), "application/json", "byte-order mark"),
    (json.dumps(TASK).encode(), "application/json; charset=latin-1", "charset=latin-1"),
])
def test_json_that_is_not_utf8_is_refused_with_415_saying_why(supervisor, body, content_type, says):
    r = _send(supervisor, "POST", "/tasks", body, **{"Content-Type": content_type})
    assert r.status_code == 415, r.text
    assert "UTF-8" in r.json()["message"] and says in r.json()["message"], r.text
    assert supervisor.get("/tasks").json()["total"] == 0


def test_bytes_that_are_no_utf8_get_400_naming_the_offset(supervisor):
    r = _send(supervisor, "POST", "/tasks", b'{"name": "caf\xe9", "subtasks": ["a"]}')
    assert r.status_code == 400 and "not valid UTF-8: byte 13" in r.json()["message"], r.text
    ok = _send(supervisor, "POST", "/tasks", json.dumps({**TASK, "name": "café"}, ensure_ascii=False).encode(),
               **{"Content-Type": "application/json; charset=UTF-8"})
    assert ok.status_code == 201 and ok.json()["name"] == "café", ok.text  # UTF-8 proper still passes


# -- size limits -------------------------------------------------------------------------------


def _big_job(experiment_id: int, size: int) -> bytes:
    """A training-job body of about ``size`` bytes (a long list in its config)."""
    body = json.dumps({"experiment_id": experiment_id, "config": {"steps": 10, "pad": []}})
    n = max(0, (size - len(body)) // 2)
    return body.replace('"pad": []', '"pad": [' + ",".join("0" * n) + "]").encode()


def test_a_body_over_the_limit_gets_413_and_changes_nothing(supervisor, world):
    exp = world.experiment()
    before = supervisor.get("/training-jobs").json()["total"]
    body = _big_job(exp, MIB + 1000)
    assert len(body) > MIB
    r = _send(supervisor, "POST", "/training-jobs", body)
    assert r.status_code == 413, r.text
    assert r.json()["error"] == "ContentTooLarge"
    assert f"at most {MIB} bytes (RAC_MAX_BODY_BYTES)" in r.json()["message"]
    assert supervisor.get("/training-jobs").json()["total"] == before


def test_a_chunked_body_without_content_length_is_cut_off_at_the_limit(supervisor, world):
    exp = world.experiment()
    body = _big_job(exp, 3 * MIB)
    sent = []

    async def chunks() -> AsyncIterator[bytes]:
        for i in range(0, len(body), 64 * 1024):
            sent.append(i)
            yield body[i : i + 64 * 1024]

    r = supervisor.request("POST", "/training-jobs", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.request.headers.get("transfer-encoding") == "chunked" and "content-length" not in r.request.headers
    assert r.status_code == 413 and "more than" in r.json()["message"], r.text
    assert len(sent) * 64 * 1024 <= MIB + 2 * 64 * 1024  # reading stopped just past the limit
    assert supervisor.get("/training-jobs").json()["total"] == 0


def test_the_limit_is_a_setting(tmp_path, sqlite_url):
    settings = make_settings(tmp_path / "data", sqlite_url).model_copy(update={"max_body_bytes": 4096})
    app = create_app(settings)
    try:
        api = Api(app, ADMIN_TOKEN)
        ok = api.post("/tasks", json={"name": "t", "description": "x" * 3000, "subtasks": ["a"]})
        assert ok.status_code == 201, ok.text
        big = api.post("/tasks", json={"name": "u", "description": "x" * 5000, "subtasks": ["a"]})
        assert big.status_code == 413 and "at most 4096 bytes" in big.json()["message"]
    finally:
        app.state.db.dispose()
    assert Settings(admin_token=ADMIN_TOKEN).max_body_bytes == MIB


def test_the_limit_is_read_from_the_environment(monkeypatch):
    monkeypatch.setenv("RAC_MAX_BODY_BYTES", "65536")
    assert Settings(admin_token=ADMIN_TOKEN).max_body_bytes == 65536


@pytest.mark.parametrize(
    ("route", "field"),
    [("/training-jobs", "config"), ("/experiments", "config"), ("/checkpoints", "metrics")],
)
def test_free_form_json_fields_have_a_depth_and_size_limit(supervisor, world, route, field):
    exp = world.experiment()
    bodies = {
        "/training-jobs": {"experiment_id": exp},
        "/experiments": {"name": "deep", "task_id": world.task(), "protocol": "rac", "round_budget": 10,
                         "num_rounds": 1},
        "/checkpoints": {"experiment_id": exp, "path": "artifacts/deep.pt"},
    }
    before = supervisor.get(route).json()["total"]
    deep: dict = {"leaf": 1}
    for _ in range(MAX_JSON_DEPTH):
        deep = {"a": deep}
    r = supervisor.post(route, json={**bodies[route], field: deep})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", field]
    assert f"nests deeper than {MAX_JSON_DEPTH} levels" in r.json()["message"]

    huge = {"pad": "x" * MAX_JSON_CHARS}
    r = supervisor.post(route, json={**bodies[route], field: huge})
    assert r.status_code == 422 and f"at most {MAX_JSON_CHARS}" in r.json()["message"], r.text
    assert r.json()["detail"][0]["loc"] == ["body", field]

    r = supervisor.post(route, json={**bodies[route], field: {"note": "a\u0000b"}})
    assert r.status_code == 422 and "NUL" in r.json()["message"], r.text
    assert supervisor.get(route).json()["total"] == before

    ok = supervisor.post(route, json={**bodies[route], field: {"a": {"b": [1, 2.5, "c"]}}})
    assert ok.status_code == 201, ok.text


def test_json_nested_past_what_the_parser_reads_is_refused_not_a_crash(supervisor):
    r = _send(supervisor, "POST", "/tasks", b"[" * 100_000 + b"]" * 100_000)
    assert 400 <= r.status_code < 500 and r.json()["message"], r.text


# -- strict types ------------------------------------------------------------------------------

WRONG = {
    "boolean": [0, 1, "true", None],
    "integer": [False, True, "3", 3.5],  # 3.0 is the JSON number 3: see the test below
    "number": [False, True, "1.5"],
}


def _types(prop: dict) -> set[str]:
    options = prop.get("anyOf", [prop])
    return {o.get("type") for o in options if o.get("type") and o.get("type") != "null"}


def test_numbers_and_flags_of_every_request_body_take_only_their_own_json_type(openapi_doc, admin, world):
    world.episode()
    checked = set()
    for method, path, example, schema in body_operations(openapi_doc):
        for name, prop in schema.get("properties", {}).items():
            kinds = _types(prop) & set(WRONG)
            if not kinds:
                continue
            nullable = any(o.get("type") == "null" for o in prop.get("anyOf", []))
            for value in (v for kind in kinds for v in WRONG[kind]):
                if value is None and nullable:
                    continue
                body = {**copy.deepcopy(example), name: value}
                r = admin.request(method, path, json=body)
                assert r.status_code == 422, f"{method} {path} {name}={value!r}: {r.status_code} {r.text[:200]}"
                assert any(d["loc"][:2] == ["body", name] for d in r.json()["detail"]), r.text
            checked.add((kinds.pop(), name))
    names = {name for _, name in checked}
    assert {"is_active", "score", "budget", "round_budget", "experiment_id", "sigma_px"} <= names, checked


def test_an_integer_written_with_a_zero_fraction_is_that_integer(supervisor, world):
    # JSON has one number type and the schema's "integer" takes any number with a zero fraction
    # (schemathesis sends 140.0 as a valid integer): the server takes what its schema promises
    task = world.task()
    r = supervisor.post("/experiments", json={"name": "e", "task_id": float(task), "protocol": "rac",
                                              "round_budget": 140.0, "num_rounds": 2.0})
    assert r.status_code == 201, r.text
    assert r.json()["round_budget"] == 140 and r.json()["task_id"] == task
    refused = supervisor.post("/experiments", json={"name": "f", "task_id": task, "protocol": "rac",
                                                    "round_budget": 140.5, "num_rounds": 2})
    assert refused.status_code == 422 and "round_budget" in refused.json()["message"]
    too_big = supervisor.post("/experiments", json={"name": "g", "task_id": task, "protocol": "rac",
                                                    "round_budget": 1e300, "num_rounds": 2})
    assert too_big.status_code == 422 and "round_budget" in too_big.json()["message"]


def test_every_bound_the_server_checks_is_in_the_schema_as_json_schema_says_it(openapi_doc):
    # pydantic writes bounds it cannot place as its own "ge"/"le" keys, which no client reads
    text = json.dumps(openapi_doc)
    assert '"ge":' not in text and '"le":' not in text
    seed = openapi_doc["components"]["schemas"]["EpisodeStart"]["properties"]["seed"]["anyOf"][0]
    assert (seed["minimum"], seed["maximum"]) == (0, 2**31 - 1)


def test_a_path_name_with_a_control_or_tag_character_is_refused_as_the_schema_says(openapi_doc, supervisor):
    import re

    spec = openapi_doc["paths"]["/api/v1/studies/{name}"]["get"]["parameters"]
    pattern = next(p for p in spec if p["name"] == "name")["schema"]["pattern"]
    assert not re.fullmatch(pattern, "a\x00b") and re.fullmatch(pattern, "pilot study")
    r = supervisor.get("/studies/a%00b")
    assert r.status_code == 422 and "name" in r.json()["message"], r.text
    assert not re.fullmatch(pattern, "a\U000e0041b")  # a tag character, past U+FFFF: no name either
    r = supervisor.get("/studies/a%F3%A0%81%81b")
    assert r.status_code == 422 and "holds U+E0041 TAG LATIN CAPITAL LETTER A" in r.json()["message"], r.text


def test_the_openapi_document_lists_the_answers_a_body_can_get(openapi_doc):
    doc = openapi_doc
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            if "requestBody" in op:
                assert {"400", "413", "422"} <= set(op["responses"]), f"{method} {path}"
                assert "RAC_MAX_BODY_BYTES" in op["responses"]["413"]["description"]


def test_a_name_of_only_spaces_is_refused_by_the_schema_too(openapi_doc, supervisor):
    import re

    pattern = _resolve(openapi_doc, {"$ref": "#/components/schemas/TaskCreate"})["properties"]["name"]["pattern"]
    assert re.fullmatch(pattern, "shirt hanging") and not re.fullmatch(pattern, " ")
    r = supervisor.post("/tasks", json={"name": " ", "subtasks": ["a"]})
    assert r.status_code == 422 and "body.name" in r.json()["message"]


def _property(doc: dict, component: str, name: str) -> dict:
    return _resolve(doc, {"$ref": f"#/components/schemas/{component}"})["properties"][name]


@pytest.mark.parametrize(
    ("route", "body", "field", "text"),
    [
        ("/tasks", {"name": "\ufeff", "subtasks": ["a"]}, "body.name", "\ufeff"),  # a lone BOM
        ("/tasks", {"name": "t", "subtasks": ["a", "\ufeff\u3000"]}, "body.subtasks.1", "\ufeff\u3000"),
        ("/stations", {"name": "\u2028\u00a0\u2000"}, "body.name", "\u2028\u00a0\u2000"),
        ("/users", {"name": "\ufeff ", "role": "operator"}, "body.name", "\ufeff "),
    ],
)
def test_a_name_of_a_bom_or_odd_whitespace_is_refused_as_the_schema_says(openapi_doc, admin, route, body, field, text):
    pattern = _property(openapi_doc, "TaskCreate", "name")["pattern"]
    assert not re.fullmatch(pattern, text)  # what a client reading the schema is told
    before = _counts(admin)
    r = admin.post(route, json=body)
    assert r.status_code == 422, r.text
    assert field in r.json()["message"] and "whitespace" in r.json()["message"]
    assert _counts(admin) == before


def test_a_bom_or_odd_whitespace_around_a_name_is_trimmed(supervisor):
    r = supervisor.post("/tasks", json={"name": "\ufeffshirt\u3000", "subtasks": ["\u2028reach", "grasp\ufeff"]})
    assert r.status_code == 201, r.text
    assert (r.json()["name"], r.json()["subtasks"]) == ("shirt", ["reach", "grasp"])
    assert supervisor.post("/tasks", json={"name": "shirt", "subtasks": ["a"]}).status_code == 409


def test_a_name_is_measured_as_sent_as_the_schema_says(openapi_doc, supervisor):
    assert _property(openapi_doc, "TaskCreate", "name")["maxLength"] == 128
    before = supervisor.get("/tasks").json()["total"]
    r = supervisor.post("/tasks", json={"name": "t" * 128 + " ", "subtasks": ["a"]})
    assert r.status_code == 422 and "body.name" in r.json()["message"]
    assert supervisor.get("/tasks").json()["total"] == before


def test_a_reason_of_a_bom_is_refused_and_the_episode_stays_in(supervisor, world):
    episode = world.episode()
    r = supervisor.post(f"/episodes/{episode}/exclude", json={"reason": "\ufeff\u205f"})
    assert r.status_code == 422 and "body.reason" in r.json()["message"] and "whitespace" in r.json()["message"]
    assert supervisor.get(f"/episodes/{episode}").json()["excluded"] is False


# every control, format and separator character of the Basic Multilingual Plane (where every
# engine's whitespace lies: U+FEFF is a format character, U+0085 a control) and one in 97 of the
# rest, alone, before a letter and between two: what the published pattern and maxLength say of
# each, in ECMA-262 (node) and Python, against the server
_SWEEP = [c for c in map(chr, range(0x10000)) if not 0xD800 <= ord(c) < 0xE000
          and (unicodedata.category(c) in {"Cc", "Cf", "Zs", "Zl", "Zp"} or ord(c) % 97 == 0)]
_FORMS = [form for c in _SWEEP for form in (c, c + "a", "a" + c, "a" + c + "b")]
_ECMA_VERDICTS = r"""
const [pattern, maxLength] = [new RegExp(process.argv[1]), Number(process.argv[2])];
const texts = JSON.parse(require("fs").readFileSync(0, "utf8"));
console.log(JSON.stringify(texts.map((t) => pattern.test(t) && [...t].length <= maxLength)));
"""


_BASE = {TaskCreate: {"subtasks": ["a"]}, EpisodeExclude: {}}  # the rest of a valid body


def _server_takes(model, field: str, text: str) -> bool:
    try:
        model.model_validate({**_BASE[model], field: text})
    except ValueError:
        return False
    return True


@pytest.mark.skipif(shutil.which("node") is None, reason="node runs ECMA-262's regular expressions")
@pytest.mark.parametrize(("model", "field"), [(TaskCreate, "name"), (EpisodeExclude, "reason")])
def test_the_published_pattern_and_the_server_agree_on_every_character(openapi_doc, model, field):
    schema = _property(openapi_doc, model.__name__, field)
    out = subprocess.run(["node", "-e", _ECMA_VERDICTS, schema["pattern"], str(schema["maxLength"])],
                         input=json.dumps(_FORMS), capture_output=True, text=True, check=True, timeout=300).stdout
    ecma = json.loads(out)
    python = re.compile(schema["pattern"])
    disagree = [t for t, e in zip(_FORMS, ecma, strict=True)
                if not (e == bool(python.fullmatch(t)) == _server_takes(model, field, t))]
    assert not disagree, [ascii(t) for t in disagree[:10]]
    # and what they agree on is the rule (rac_core.text): no format character inside a name; a text
    # may hold one, but not only those
    inside = {t: e for t, e in zip(_FORMS, ecma, strict=True) if len(t) == 3 and unicodedata.category(t[1]) == "Cf"}
    assert inside and (not any(inside.values()) if model is TaskCreate else all(inside.values()))
    alone = {t: e for t, e in zip(_FORMS, ecma, strict=True) if len(t) == 1 and unicodedata.category(t) == "Cf"}
    assert alone and not any(alone.values())


@pytest.mark.parametrize(
    ("route", "body", "field"),
    [
        ("/tasks", {"name": "shirt\u200bhanging", "subtasks": ["a"]}, "body.name"),
        ("/tasks", {"name": "t", "subtasks": ["reach", "\u200b"]}, "body.subtasks.1"),
        ("/stations", {"name": "\u200b"}, "body.name"),
        ("/users", {"name": "al\u200bice", "role": "operator"}, "body.name"),
        ("/users", {"name": "\u202eecila", "role": "admin"}, "body.name"),  # a bidi override
        ("/users", {"name": "ali\ufeffce", "role": "operator"}, "body.name"),  # a BOM inside
    ],
)
def test_a_name_with_a_format_character_is_refused_naming_the_field(openapi_doc, admin, route, body, field):
    assert not re.fullmatch(_property(openapi_doc, "UserCreate", "name")["pattern"], "al\u200bice")
    before = _counts(admin)
    r = admin.post(route, json=body)
    assert r.status_code == 422, r.text
    assert f"{field}: holds U+" in r.json()["message"] and "a format character" in r.json()["message"], r.text
    assert _counts(admin) == before


@pytest.mark.parametrize(
    ("route", "body", "words"),
    [
        ("/users", {"name": "al\U000e0041ice", "role": "operator"},
         "body.name: holds U+E0041 TAG LATIN CAPITAL LETTER A, a format character"),
        ("/tasks", {"name": "t", "subtasks": ["reach", "seat\U000e0041"]},
         "body.subtasks.1: holds U+E0041 TAG LATIN CAPITAL LETTER A, a format character"),
        # a subdivision flag (England): a black flag and tags, which show as one flag or as nothing
        ("/stations", {"name": "\U0001f3f4\U000e0067\U000e0062\U000e0065\U000e006e\U000e0067\U000e007f"},
         "body.name: holds U+E0067 TAG LATIN SMALL LETTER G, a format character"),
    ],
)
def test_a_name_with_a_format_character_past_the_plane_is_refused_naming_it(openapi_doc, admin, route, body, words):
    pattern = _property(openapi_doc, "UserCreate", "name")["pattern"]
    assert not re.fullmatch(pattern, "al\U000e0041ice") and re.fullmatch(pattern, "\U0001f916 bot")
    before = _counts(admin)
    r = admin.post(route, json=body)
    assert r.status_code == 422, r.text
    assert words in r.json()["message"], r.text
    assert _counts(admin) == before


def test_a_name_with_a_format_character_cannot_rename_either(supervisor, world):
    task, exp = world.task(), world.experiment()
    names = supervisor.get(f"/tasks/{task}").json()["name"], supervisor.get(f"/experiments/{exp}").json()["name"]
    r = supervisor.patch(f"/tasks/{task}", json={"name": "t\u2060x"})
    assert r.status_code == 422 and "body.name: holds U+2060 WORD JOINER" in r.json()["message"], r.text
    r = supervisor.patch(f"/experiments/{exp}", json={"name": "\u200de"})
    assert r.status_code == 422 and "body.name: holds U+200D" in r.json()["message"], r.text
    after = supervisor.get(f"/tasks/{task}").json()["name"], supervisor.get(f"/experiments/{exp}").json()["name"]
    assert after == names


def test_a_reason_may_hold_a_format_character_but_not_only_those(supervisor, world):
    episode = world.episode()
    r = supervisor.post(f"/episodes/{episode}/exclude", json={"reason": "\u200b\u2060 "})
    assert r.status_code == 422 and "body.reason" in r.json()["message"] and "format" in r.json()["message"]
    assert supervisor.get(f"/episodes/{episode}").json()["excluded"] is False
    r = supervisor.post(f"/episodes/{episode}/exclude", json={"reason": "\u0645\u06cc\u200c\u062e grasp slipped"})
    assert r.status_code == 200, r.text


# -- over a real socket --------------------------------------------------------------------------


@pytest.fixture
def live_url(tmp_path, sqlite_url) -> Iterator[str]:
    """The app served by uvicorn in this process on a free port."""
    app = create_app(make_settings(tmp_path / "data", sqlite_url))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: server.started, 20, "uvicorn never started")
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


@pytest.mark.slow
def test_a_live_server_refuses_a_big_chunked_upload_early_and_stays_responsive(live_url):
    with httpx.Client(base_url=live_url + API, headers=AUTH, timeout=30) as client:
        exp = client.post("/tasks", json={"name": "t", "subtasks": ["a"]}).json()["id"]
        exp = client.post("/experiments", json={"name": "e", "task_id": exp, "protocol": "rac",
                                                "round_budget": 10, "num_rounds": 1}).json()["id"]
        body = _big_job(exp, 50 * MIB)
        served = []

        def chunks() -> Iterator[bytes]:
            for i in range(0, len(body), 256 * 1024):
                served.append(i)
                yield body[i : i + 256 * 1024]

        started = time.monotonic()
        with httpx.Client(base_url=live_url + API, headers=AUTH, timeout=30) as uploader:
            r = uploader.post("/training-jobs", content=chunks(), headers={"Content-Type": "application/json"})
        took = time.monotonic() - started
        assert r.status_code == 413 and r.json()["error"] == "ContentTooLarge", r.text
        assert len(served) * 256 * 1024 < 50 * MIB  # the client was stopped well before the end
        assert took < 10, took
        health = client.get("/health")
        assert health.status_code == 200
        assert client.get("/training-jobs").json()["total"] == 0
        r = client.post("/tasks", content=b'{"name": "\\ud800", "subtasks": ["a"]}',
                        headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "name"]
        assert client.get("/health").status_code == 200  # the same connection goes on
