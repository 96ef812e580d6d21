"""The guard every HTTP request body passes before a route sees it: a size limit, and text that
can be encoded.

- **Size.** At most ``Settings.max_body_bytes`` (``RAC_MAX_BODY_BYTES``, 1 MiB by default).
  An announced ``Content-Length`` over the limit is refused before anything is read; a body
  without one (chunked transfer) is counted as it arrives and refused as soon as it is over,
  so a client cannot make the server hold more than the limit. 413, nothing changes.
- **Text.** JSON can spell a lone UTF-16 surrogate (``"\\ud800"``; Python's JSON reader also
  turns such raw bytes into one). It is no character: it can be neither stored nor echoed in an
  answer. A JSON body holding one, in a key or a value, is refused with 422 naming the field,
  for every route, whatever its schema (a plain ``str`` field would let it through).

- **Type.** Every route reads JSON: a body sent as anything else (``text/plain``, a form) gets
  415 naming the type, before a route could misread it (FastAPI alone answers 422, "not a
  valid dictionary"). No Content-Type at all is read as JSON.
- **Encoding.** JSON between systems is UTF-8 without a byte-order mark (RFC 8259 8.1), but
  Python's JSON reader also takes UTF-16, UTF-32 and a BOM. Those get 415, a charset other than
  UTF-8 in the Content-Type too; bytes that are no UTF-8 at all get 400 naming the offset.

Websocket messages have their own limits (``rac_core.teleop.MAX_MESSAGE_CHARS``).
"""

from __future__ import annotations

import email.message
import json
import re

from starlette.datastructures import Headers
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api.errors import error_body, validation_body
from server.api.schemas.common import first_unencodable

# A surrogate escape (\uD800-\uDFFF) or the raw bytes of one: only bodies with one of these are
# parsed here (a valid surrogate pair, e.g. an escaped emoji, matches too and passes the check).
_MAYBE_SURROGATE = re.compile(rb"\\u[dD][89a-fA-F]|\xed[\xa0-\xbf]")


def is_json(content_type: str | None) -> bool:
    """Whether FastAPI reads a body with this Content-Type as JSON (no type at all counts)."""
    if not content_type:
        return True
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (subtype == "json" or subtype.endswith("+json"))


def charset_of(content_type: str | None) -> str | None:
    """The ``charset`` parameter of a Content-Type, lower case (None when it names none)."""
    if not content_type:
        return None
    message = email.message.Message()
    message["content-type"] = content_type
    charset = message.get_param("charset")
    return charset.lower() if isinstance(charset, str) else None


def encoding_problem(body: bytes, content_type: str | None) -> tuple[int, str] | None:
    """``(status, why)`` when a JSON body is not UTF-8 without a BOM; None when it is (or when it
    is not yet known: a raw lone surrogate is left to :func:`unencodable_field`, which names its field)."""
    charset = charset_of(content_type)
    if charset is not None and charset not in ("utf-8", "utf8"):
        return 415, f"JSON bodies must be UTF-8; the Content-Type says charset={charset}"
    if body.startswith(b"\xef\xbb\xbf"):
        return 415, "JSON bodies must be UTF-8 without a byte-order mark; this one starts with one"
    encoding = json.detect_encoding(body)
    if encoding != "utf-8":
        return 415, f"JSON bodies must be UTF-8; this one is {encoding.upper()}"
    return None


def utf8_error(body: bytes) -> str | None:
    """Why ``body`` is not UTF-8 (None if it is; surrogates are left to the field check)."""
    try:
        body.decode("utf-8", "surrogatepass")
    except UnicodeDecodeError as exc:
        return f"the body is not valid UTF-8: byte {exc.start} ({body[exc.start:exc.start + 1]!r}) {exc.reason}"
    return None


def unencodable_field(body: bytes) -> tuple[tuple[str | int, ...], str] | None:
    """``(path, text)`` of the first key or string of a JSON body that is not valid Unicode; None if
    there is none or the body is not JSON (the route's own parsing then answers)."""
    if not _MAYBE_SURROGATE.search(body):
        return None
    try:
        value = json.loads(body)
    except (ValueError, RecursionError):
        return None
    return first_unencodable(value)


class BodyGuard:
    """ASGI middleware: refuse request bodies over ``max_bytes`` (413), not JSON or not UTF-8 (415,
    400), or with unencodable text (422)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes  # bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        length = headers.get("content-length", "")
        if length.isdigit() and int(length) > self.max_bytes:
            await self._too_large(scope, receive, send, f"{int(length)} bytes announced")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client left before its body arrived: there is no one to answer
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._too_large(scope, receive, send, f"more than {self.max_bytes} bytes sent")
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        content_type = headers.get("content-type")
        if body and not is_json(content_type):
            message = f"request bodies are JSON: send Content-Type application/json, not {content_type}"
            await JSONResponse(error_body(message, "UnsupportedMediaType"), status_code=415)(scope, receive, send)
            return
        if body:
            problem = encoding_problem(body, content_type)
            if problem is not None:
                status, message = problem
                await JSONResponse(error_body(message, "UnsupportedMediaType"), status_code=status)(
                    scope, receive, send)
                return
            found = unencodable_field(body)
            if found is not None:
                path, text = found
                error = {
                    "type": "string_unicode",
                    "loc": ["body", *path],
                    "msg": "text must be valid Unicode; a lone UTF-16 surrogate is no character",
                    "input": text,
                }
                await JSONResponse(validation_body([error]), status_code=422)(scope, receive, send)
                return
            not_utf8 = utf8_error(body)
            if not_utf8 is not None:
                await JSONResponse(error_body(not_utf8, "BadRequest"), status_code=400)(scope, receive, send)
                return
        await self.app(scope, _replay(body, receive), send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, what: str) -> None:
        message = f"request body too large: {what}; at most {self.max_bytes} bytes (RAC_MAX_BODY_BYTES)"
        # the rest of the body is left unread, so this connection cannot carry another request
        response = JSONResponse(error_body(message, "ContentTooLarge"), status_code=413,
                                headers={"Connection": "close"})
        await response(scope, receive, send)


def _replay(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that hands the app the body already read, then the client's later messages."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay
