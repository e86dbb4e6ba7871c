"""One error body for every refusal, and an OpenAPI document that declares each status an
operation can answer (the fuzz run in tests/system checks the answers against it)."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.api.problems import MEDIA_TYPE, Problem, allowed_methods
from server.models import Role

X = "00000000-0000-4000-8000-000000000000"


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def assert_problem(response: Any, status: int) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith(MEDIA_TYPE), response.headers
    body = Problem.model_validate(response.json())  # the declared shape, nothing else
    assert body.status == status and isinstance(body.detail, str) and body.detail
    return dict(response.json())


def test_every_refusal_is_a_problem(client: TestClient, tokens: dict[Role, str]) -> None:
    op, viewer = auth(tokens[Role.OPERATOR]), auth(tokens[Role.VIEWER])
    assert_problem(client.get("/api/v1/sessions"), 401)
    assert_problem(client.post("/api/v1/tokens", json={"role": "viewer", "name": "x"},
                               headers=viewer), 403)
    assert_problem(client.get(f"/api/v1/sessions/{X}", headers=op), 404)
    assert_problem(client.post("/api/v1/sessions", content=b"{}",
                               headers={**op, "Content-Type": "text/plain"}), 415)
    assert_problem(client.post("/api/v1/sessions", content=b"x" * 2_000_000,
                               headers={**op, "Content-Type": "application/json"}), 413)
    assert_problem(client.post(f"/api/v1/jobs/{X}/cancel", headers=op), 404)
    # A 422 lists each invalid field, and says the first ones in its detail.
    invalid = assert_problem(client.post("/api/v1/sessions", json={"name": 7, "task": True},
                                         headers=op), 422)
    assert {tuple(e["loc"]) for e in invalid["errors"]} == {("body", "name"),
                                                           ("body", "task")}
    assert "body.name" in invalid["detail"]
    # A reference to nothing in a body is a 409: not the path's resource missing (404),
    # not a malformed request (422).
    assert_problem(client.post("/api/v1/jobs", json={"kind": "finetune",
                                                     "base_policy_id": X}, headers=op), 409)
    made = client.post("/api/v1/sessions", json={"name": "refs", "task": "pick"}, headers=op)
    rounds = f"/api/v1/sessions/{made.json()['id']}/rounds"
    refused = assert_problem(client.post(rounds, json={"kind": "dagger", "policy_id": X},
                                         headers=op), 409)
    assert f"policy {X} does not exist" in refused["detail"]
    # Rules between fields are the model's, and answered as any invalid field is.
    rule = assert_problem(client.post("/api/v1/jobs", json={"kind": "finetune"}, headers=op),
                          422)
    assert "needs base_policy_id" in rule["detail"]


def test_a_wrong_method_is_405_naming_every_method_of_the_path(client: TestClient,
                                                               tokens: dict[Role, str]) -> None:
    # GET and POST on /episodes are two routes; the router alone named only one of them.
    response = client.put("/api/v1/episodes", headers=auth(tokens[Role.OPERATOR]))
    assert_problem(response, 405)
    assert response.headers["allow"] == "GET, POST"
    # A literal path is not the parameter beside it: /jobs/claim takes POST only, where
    # /jobs/{job_id} takes GET (so a GET of it is a 404 for the job "claim").
    response = client.options("/api/v1/jobs/claim", headers=auth(tokens[Role.WORKER]))
    assert_problem(response, 405)
    assert response.headers["allow"] == "POST"
    # Not a body check first: an undeclared method with a non-JSON body is still a 405.
    response = client.post(f"/api/v1/artifacts/{'0' * 64}", content=b"\x89PNG",
                           headers={**auth(tokens[Role.WORKER]),
                                    "Content-Type": "application/octet-stream"})
    assert_problem(response, 405)


@pytest.mark.parametrize("value", [True, "5", 5.5])
def test_an_integer_is_what_json_schema_calls_one(client: TestClient, tokens: dict[Role, str],
                                                   value: Any) -> None:
    body = {"kind": "from_scratch", "priority": value}
    assert_problem(client.post("/api/v1/jobs", json=body, headers=auth(tokens[Role.OPERATOR])),
                   422)


def test_an_integral_number_is_an_integer(client: TestClient, tokens: dict[Role, str]) -> None:
    created = client.post("/api/v1/jobs", json={"kind": "from_scratch", "priority": 5.0},
                          headers=auth(tokens[Role.OPERATOR]))
    assert created.status_code == 201, created.text
    assert created.json()["priority"] == 5


def test_the_document_declares_each_refusal_with_the_problem_body(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            codes = set(op["responses"])
            refusals = {c for c in codes if int(c) >= 400}
            assert "503" in codes, (method, path)
            if op.get("security"):
                assert {"401", "429"} <= codes, (method, path)
            if any(r for req in op.get("security", []) for r in req.values()):
                assert "403" in codes, (method, path)  # a role is named, so it can be refused
            if "requestBody" in op:
                assert {"400", "413", "415", "422"} <= codes, (method, path)
            if "{" in path:
                assert "404" in codes, (method, path)
            for code in refusals:
                content = op["responses"][code]["content"]
                assert content == {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/"
                                                                     "Problem"}}}, (path, code)
    # The roles that may call an operation are in its security requirement.
    assert spec["paths"]["/api/v1/tokens"]["post"]["security"] == [{"HTTPBearer": ["admin"]}]
    # Created resources link to the operations on them.
    links = spec["paths"]["/api/v1/jobs"]["post"]["responses"]["201"]["links"]
    assert all(link["parameters"] == {"job_id": "$response.body#/id"}
               for link in links.values()) and len(links) == 5
    assert allowed_methods(spec, "/api/v1/sessions/abc") == ["GET", "PATCH"]
    # Bounds are JSON Schema's keywords: pydantic's own names for them ("ge": an optional
    # integer's bound) mean nothing to a client, which would take -5 for valid.
    assert not set(_keys(spec)) & {"ge", "gt", "le", "lt"}


def _keys(value: Any) -> Any:
    if isinstance(value, dict):
        for key, inner in value.items():
            if key == "properties":  # property names are the API's, not keywords
                for schema in inner.values():
                    yield from _keys(schema)
            else:
                yield key
                yield from _keys(inner)
    elif isinstance(value, list):
        for inner in value:
            yield from _keys(inner)
