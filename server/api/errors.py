"""The one place where errors become HTTP responses.

Domain errors from ``rac_core.errors`` map to status codes (NotFound 404, Conflict 409,
InvalidInput 422, PermissionDenied 403). Every error body has a readable top-level
``message``; validation errors also keep FastAPI's ``detail`` list, which names each field.
"""

from __future__ import annotations

import math
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError, WebSocketRequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from rac_core.errors import Conflict, InvalidInput, NotFound, PermissionDenied, RacError
from server.api.auth import websocket_credentials
from server.api.schemas.common import encodable

WS_INVALID_INPUT = 4422  # the close code of a websocket whose path or query is invalid (4000 + HTTP status)
MAX_CLOSE_REASON_BYTES = 123  # what a websocket close frame's reason may hold (RFC 6455)

STATUS_OF: dict[type[RacError], int] = {
    NotFound: 404,
    Conflict: 409,
    InvalidInput: 422,
    PermissionDenied: 403,
}


class ErrorBody(BaseModel):
    """What every error response carries."""

    message: str = Field(description="What went wrong, in words", examples=["round 1 (id 4) of experiment 2 is closed, not collecting"])
    error: str = Field(description="Error type", examples=["Conflict"])
    detail: Any = Field(None, description="Field-level details (validation errors) or the message again")


def status_for(exc: RacError) -> int:
    """HTTP status for a domain error: the nearest mapped base class, 400 for any other RacError."""
    for cls in type(exc).__mro__:
        if cls in STATUS_OF:
            return STATUS_OF[cls]
    return 400


def json_safe(value: Any) -> Any:
    """``value`` made renderable as strict JSON.

    Error bodies echo the offending input, which may be 1e999 parsed as infinity, raw
    bytes that are not UTF-8, text with a lone UTF-16 surrogate, or an exception object;
    rendering them must not turn a 422 into a 500. Non-finite floats and unknown objects
    become strings, bytes are decoded with replacement characters, and a surrogate is
    written as its escape (``"\\ud800"``).
    """
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, str):
        return value if encodable(value) else value.encode("utf-8", "backslashreplace").decode("utf-8")
    if value is None or isinstance(value, int | float | bool):
        return value
    if isinstance(value, bytes | bytearray):
        return bytes(value[:1000]).decode("utf-8", "replace")
    if isinstance(value, dict):
        return {json_safe(str(k)): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v) for v in value]
    return str(value)


def error_body(message: str, error: str, detail: Any = None) -> dict[str, Any]:
    """The JSON body of an error answer (the :class:`ErrorBody` shape), safe to render."""
    return json_safe({"message": message, "error": error, "detail": detail if detail is not None else message})


def validation_body(errors: list[dict[str, Any]]) -> dict[str, Any]:
    """The 422 body for field errors in pydantic's shape (``loc``, ``msg``, ``type``, ``input``)."""
    errors = json_safe(errors)
    message = "; ".join(f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors) or "invalid request"
    return error_body(f"invalid request: {message}", "ValidationError", errors)


def _context(exc: RacError) -> dict[str, Any]:
    return json_safe(exc.context)


async def _rac_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RacError)
    body = error_body(exc.message, type(exc).__name__)
    if exc.context:
        body["context"] = _context(exc)
    return JSONResponse(body, status_code=status_for(exc))


def _loc(loc: Any) -> str:
    return ".".join(str(p) for p in loc) if isinstance(loc, (list, tuple)) else str(loc)


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(validation_body(list(exc.errors())), status_code=422)


# The methods a 405's Allow header may name, in the order it names them.
HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """The methods the app's router would dispatch for ``request``'s path, in ``HTTP_METHODS`` order.

    FastAPI registers one route per method, so Starlette's 405 names only the methods of the
    first route whose path matched (``Allow: GET`` for a path that also takes POST). This asks
    every route, as the router would, whether it takes the path with each method. HEAD is
    listed where a HEAD request would be served: Starlette's own routes add it to GET, FastAPI's
    API routes do not. Mounts (static files) answer every method themselves and are left out.
    """
    routes = [route for route in request.app.router.routes if not isinstance(route, Mount)]
    allowed = []
    for method in HTTP_METHODS:
        probe = {**request.scope, "method": method}
        if any(route.matches(probe)[0] is Match.FULL for route in routes):
            allowed.append(method)
    return allowed


def _allow_header(request: Request, exc: StarletteHTTPException) -> dict[str, str] | None:
    headers = dict(getattr(exc, "headers", None) or {})
    named = {m.strip().upper() for m in headers.pop("Allow", "").split(",") if m.strip()}
    named.update(allowed_methods(request))
    if named:
        order = {method: i for i, method in enumerate(HTTP_METHODS)}
        headers["Allow"] = ", ".join(sorted(named, key=lambda m: (order.get(m, len(order)), m)))
    return headers or None


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    try:
        name = HTTPStatus(exc.status_code).phrase.title().replace(" ", "").replace("-", "")
    except ValueError:
        name = "HTTPError"
    headers = getattr(exc, "headers", None)
    if exc.status_code == 405:
        headers = _allow_header(request, exc)
        allow = headers.get("Allow") if headers else None
        message = f"{request.method} is not allowed on {request.url.path}" + (f"; allowed: {allow}" if allow else "")
    return JSONResponse(error_body(message, name), status_code=exc.status_code, headers=headers)


def close_reason(message: str) -> str:
    """``message`` cut to what a close frame's reason can carry (whole characters)."""
    data = message.encode("utf-8")
    if len(data) <= MAX_CLOSE_REASON_BYTES:
        return message
    return data[:MAX_CLOSE_REASON_BYTES - 3].decode("utf-8", "ignore") + "..."


async def _websocket_validation_error(websocket: WebSocket, exc: Exception) -> None:
    """A websocket whose path does not validate (a station id out of 1..2**31-1, not a number):
    accepted only to hear why, in an error frame as the sockets' other refusals, then closed
    with 4422 and the same words as the reason (FastAPI's own answer is a bare 1008 before the
    handshake, which a browser reports as a failed connection)."""
    assert isinstance(exc, WebSocketRequestValidationError)
    message = validation_body(list(exc.errors()))["message"]
    await websocket.accept(subprotocol=websocket_credentials(websocket.headers, websocket.query_params).subprotocol)
    await websocket.send_json({"type": "error", "status": 422, "message": message})
    await websocket.close(code=WS_INVALID_INPUT, reason=close_reason(message))


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers on ``app``."""
    app.add_exception_handler(RacError, _rac_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(WebSocketRequestValidationError, _websocket_validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)


# Responses every authenticated route may give, for the OpenAPI document.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorBody, "description": "The body could not be read (e.g. JSON nested too deeply to parse)"},
    401: {"model": ErrorBody, "description": "No or unknown bearer token"},
    403: {"model": ErrorBody, "description": "The token's role does not allow this"},
    404: {"model": ErrorBody, "description": "An id in the path or body does not exist"},
    409: {"model": ErrorBody, "description": "The request conflicts with the current state"},
    413: {"model": ErrorBody, "description": "The request body is larger than the server's limit (RAC_MAX_BODY_BYTES)"},
    415: {"model": ErrorBody, "description": "The body is not JSON (Content-Type) or not UTF-8 without a byte-order mark"},
    422: {"model": ErrorBody, "description": "Invalid input; the message names the field"},
}
