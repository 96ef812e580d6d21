"""No bearer token in any log line: a logging filter that blanks them out.

Websocket clients authenticate with the ``Sec-WebSocket-Protocol`` value (``rac.token.<T>``) or
an ``Authorization: Bearer`` header, which no access log prints. Old clients may still put the
token in the URL (``?token=T``), and uvicorn logs every URL it serves, query string included
(``"WebSocket /ws/teleop/1?token=rac_..." [accepted]``). Whoever reads such a log could drive a
station, which undoes storing only the token's hash.

:func:`install_token_redaction` puts :class:`TokenRedaction` on the loggers that print what a
client sent: uvicorn's (access lines, websocket lines, ASGI traces with the headers) and
websockets'. ``server.api.app.create_app`` calls it, so every server of this app redacts, whoever
starts uvicorn (``rac serve``, ``webui.live.LiveStack``, tests, benches). The filter stays on a
logger when uvicorn (re)configures logging: ``logging.config.dictConfig`` replaces a logger's
handlers, not its filters.
"""

from __future__ import annotations

import logging
import re

REDACTED = "<redacted>"

# loggers whose lines can hold a URL or request headers (a logger's filter sees only the records
# logged on it, not those of its children, so every one is named)
REDACTED_LOGGERS = (
    "uvicorn",
    "uvicorn.error",
    "uvicorn.access",
    "uvicorn.asgi",
    "websockets",
    "websockets.server",
    "websockets.protocol",
)

_PATTERNS = (
    # ?token=T or &token=T (also access_token=, and percent-encoded '=')
    re.compile(r"(?i)(token(?:=|%3D))[^&\s\"'#]+"),
    # the websocket subprotocol that carries a token
    re.compile(r"(rac\.token\.)[^,\s\"']+"),
    # an Authorization header value, wherever it is printed
    re.compile(r"(?i)(bearer\s+)[^\s,\"']+"),
    # a token issued by this service (server.api.auth.TOKEN_PREFIX), however it got into the text
    re.compile(r"(?<![A-Za-z0-9_-])(rac_)[A-Za-z0-9_-]{16,}"),
)


def redact(text: str) -> str:
    """``text`` with every bearer token it holds replaced by ``<redacted>``."""
    for pattern in _PATTERNS:
        text = pattern.sub(lambda m: m.group(1) + REDACTED, text)
    return text


class TokenRedaction(logging.Filter):
    """Blanks the tokens out of a record's message and arguments (the record itself is kept).

    The arguments are redacted one by one, not folded into the message: uvicorn's access
    formatter reads them by position (client, method, path, version, status).
    """

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(_redacted_arg(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: _redacted_arg(v) for k, v in record.args.items()}
        if record.exc_info and not record.exc_text:
            # a traceback's text (an exception's message may quote a URL); formatters reuse exc_text
            record.exc_text = redact(_TRACEBACKS.formatException(record.exc_info))
        return True


_TRACEBACKS = logging.Formatter()


def _redacted_arg(value: object) -> object:
    if value is None or isinstance(value, int | float):
        return value  # no token, and "%d" must still get a number
    text = value if isinstance(value, str) else str(value)
    redacted = redact(text)
    return value if redacted == text else redacted


_FILTER = TokenRedaction()


def install_token_redaction(loggers: tuple[str, ...] = REDACTED_LOGGERS) -> None:
    """Put the redaction filter on ``loggers`` (once each; calling again changes nothing)."""
    for name in loggers:
        logger = logging.getLogger(name)
        if not any(isinstance(f, TokenRedaction) for f in logger.filters):
            logger.addFilter(_FILTER)
