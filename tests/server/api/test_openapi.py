"""The OpenAPI document: bearer security, examples on every request body, typed responses."""

from __future__ import annotations

from tests.server.conftest import API


def _resolve(doc, schema):
    while "$ref" in schema:
        schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    if "anyOf" in schema:  # optional bodies: Model | None
        schema = next(_resolve(doc, s) for s in schema["anyOf"] if s.get("type") != "null")
    return schema


def test_openapi_document_describes_auth_examples_and_responses(openapi_doc):
    doc = openapi_doc
    assert doc["info"]["title"] == "RaC console API"
    assert any(s.get("scheme", "").lower() == "bearer" for s in doc["components"]["securitySchemes"].values())
    scrape = doc["paths"].pop("/metrics")["get"]  # Prometheus' conventional path, outside the versioned API
    assert scrape.get("security") and "401" in scrape["responses"]
    assert "text/plain" in next(iter(scrape["responses"]["200"]["content"]))
    for path, operations in doc["paths"].items():
        assert path.startswith(API)
        for method, op in operations.items():
            where = f"{method.upper()} {path}"
            assert op.get("summary") and op.get("description"), where
            ok = [code for code in op["responses"] if code.startswith("2")]
            assert ok, where
            if path != f"{API}/health":
                assert op.get("security"), where
                assert {"401", "403", "404", "409", "422"} <= set(op["responses"]), where
            if "requestBody" in op:
                schema = _resolve(doc, op["requestBody"]["content"]["application/json"]["schema"])
                assert schema.get("examples"), f"{where} has no request example"
            content = op["responses"][ok[0]].get("content", {})
            if ok[0] != "204":
                assert content, where


def test_list_routes_share_the_page_shape(openapi_doc):
    doc = openapi_doc
    for path, operations in doc["paths"].items():
        get = operations.get("get")
        if not get or not any(p["name"] == "limit" for p in get.get("parameters", [])):
            continue
        limit = next(p for p in get["parameters"] if p["name"] == "limit")
        assert limit["schema"]["maximum"] == 500, path
        page = _resolve(doc, get["responses"]["200"]["content"]["application/json"]["schema"])
        assert set(page["required"]) == {"items", "total", "offset", "limit"}, path
