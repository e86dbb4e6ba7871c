"""One error body for the whole API (RFC 9457 problem details), and the OpenAPI document
declaring it for every status each route can answer.

Every refusal, whether raised by a route, by FastAPI's validation, by a guard before the
body is read or by an exception handler, is a ``Problem``: ``detail`` is always one
sentence a person can read, and a 422 adds ``errors``, one entry per invalid field. The
statuses an operation can answer are derived from what its entry in the document says it
is (authenticated, role checked, has a body, has path parameters) rather than listed by
hand, so the document cannot fall behind a new route; what only a route knows (409, 507)
it declares itself.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from http import HTTPStatus
from typing import Any

from fastapi.encoders import jsonable_encoder
from pydantic import BaseModel, Field
from starlette.responses import JSONResponse

MEDIA_TYPE = "application/problem+json"


class FieldError(BaseModel):
    loc: list[str | int] = Field(description="where: body, query, path or header, then "
                                             "the field's path")
    msg: str
    type: str


class Problem(BaseModel):
    type: str = Field(default="about:blank", description="always about:blank: the status "
                                                          "says what kind of problem")
    title: str = Field(description="the status's reason phrase")
    status: int
    detail: str = Field(description="what went wrong, in a sentence")
    errors: list[FieldError] | None = Field(default=None,
                                            description="422 only: each invalid field")


def problem(status: int, detail: Any, headers: Mapping[str, str] | None = None,
            errors: list[FieldError] | None = None) -> JSONResponse:
    """The response for a refusal; ``detail`` that is not a string (an HTTPException raised
    with a list by a library) is written out as JSON text, so the shape never varies."""
    text = detail if isinstance(detail, str) else str(jsonable_encoder(detail))
    body = Problem(title=_reason(status), status=status, detail=text, errors=errors)
    return JSONResponse(body.model_dump(mode="json", exclude_none=True), status,
                        headers=dict(headers or {}), media_type=MEDIA_TYPE)


def allowed_methods(spec: Mapping[str, Any], path: str) -> list[str]:
    """The methods the OpenAPI document gives ``path`` (a request's path, not a template):
    a 405's Allow header names them all, where the router names only those of the one
    route it matched (GET and POST on /episodes are two routes)."""
    # A literal segment wins over a parameter, as in the router: /jobs/claim is not
    # /jobs/{job_id}. So the templates that match with the fewest parameters count.
    matches: list[tuple[int, set[str]]] = []
    for template, ops in spec.get("paths", {}).items():
        pattern = re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(template))
        if re.fullmatch(pattern, path):
            matches.append((template.count("{"), {m.upper() for m in ops}))
    fewest = min((n for n, _ in matches), default=0)
    return sorted(set().union(*(m for n, m in matches if n == fewest)))


def validation_problem(errors: Iterable[Mapping[str, Any]]) -> JSONResponse:
    """422 for a request that does not match its schema: the first errors in the detail
    sentence, every one in ``errors``. The input is not echoed back (it may be large, or
    not text)."""
    fields = [FieldError(loc=[_loc_part(p) for p in e.get("loc", ())], msg=str(e.get("msg")),
                         type=str(e.get("type"))) for e in errors]
    said = "; ".join(f"{'.'.join(map(str, f.loc)) or 'request'}: {f.msg}" for f in fields[:3])
    more = f" (and {len(fields) - 3} more)" if len(fields) > 3 else ""
    return problem(422, f"invalid request: {said}{more}", errors=fields)


def _loc_part(part: Any) -> str | int:
    return part if isinstance(part, int) and not isinstance(part, bool) else str(part)


def _reason(status: int) -> str:
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


# --- the OpenAPI side ---------------------------------------------------------------------

# Why each derived status can come back; a route's own description of it wins.
WHY = {
    400: "the body is not well-formed JSON",
    401: "no bearer token, or an unknown or revoked one",
    403: "the token's role may not do this",
    404: "the resource the path names does not exist",
    413: "the body is larger than this route's limit",
    415: "the body's Content-Type is not the one this route takes",
    422: "the request does not match its schema, or breaks a rule the schema cannot say",
    429: "too many unknown tokens from this address; see Retry-After",
    503: "the database is unavailable; retry after Retry-After",
}


def statuses_of(method: str, op: Mapping[str, Any]) -> set[int]:
    """Every refusal status an operation can answer, from what its OpenAPI entry says it
    is: authenticated (a security requirement), role checked (role names in it), taking
    parameters or a body."""
    found = {503}
    security = op.get("security") or []
    if security:
        found |= {401, 429}
    if any(roles for requirement in security for roles in requirement.values()):
        found.add(403)
    parameters = op.get("parameters") or []
    if parameters or "requestBody" in op:
        found.add(422)
    if any(p.get("in") == "path" for p in parameters):
        found.add(404)
    # Any body-carrying method passes the size guard, whether the route reads a body or not.
    if method.upper() in {"POST", "PUT", "PATCH", "DELETE"}:
        found.add(413)
    if "requestBody" in op:
        found |= {400, 415}
    return found


def document(spec: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI document ``spec`` with the problem body on every refusal status: those
    each operation can answer (``statuses_of``) and those a route declared itself.
    FastAPI's own HTTPValidationError, which the API never sends (see
    ``validation_problem``), goes."""
    schemas = spec.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    problem_schema = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(problem_schema.pop("$defs", {}))
    schemas["Problem"] = problem_schema
    body = {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for ops in spec.get("paths", {}).values():
        for method, op in ops.items():
            responses = op.setdefault("responses", {})
            for code in statuses_of(method, op):
                responses.setdefault(str(code), {"description": WHY.get(code, _reason(code))})
            for code, entry in responses.items():
                if code.isdigit() and int(code) >= 400:
                    if int(code) == 422 or not entry.get("description"):
                        entry["description"] = WHY.get(int(code), _reason(int(code)))
                    entry["content"] = body
    _link_created_resources(spec)
    return spec


# Where a collection's members live when it is not under the collection's own path.
MEMBERS_ELSEWHERE = {"/api/v1/sessions/{session_id}/rounds": "/api/v1/rounds"}


def _link_created_resources(spec: dict[str, Any]) -> None:
    """OpenAPI links from each POST that creates a resource to the operations on it: the
    `id` of POST /jobs's answer is the job_id of /jobs/{job_id}/... A client reads where
    an id goes next; the fuzzer's stateful phase follows them to chain calls."""
    paths = spec.get("paths", {})
    for collection, ops in paths.items():
        create = ops.get("post")
        if create is None:
            continue
        success = create["responses"].get("201") or create["responses"].get("200")
        if success is None:
            continue
        home = MEMBERS_ELSEWHERE.get(collection, collection)
        links: dict[str, Any] = {}
        for path, targets in paths.items():
            member = re.fullmatch(re.escape(home) + r"/\{(\w+)\}(/.*)?", path)
            if member is None:
                continue
            for target in targets.values():
                links[target["operationId"]] = {
                    "operationId": target["operationId"],
                    "parameters": {member.group(1): "$response.body#/id"}}
        if links:
            success["links"] = links
