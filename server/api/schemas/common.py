"""Types shared by the API schemas: bounded names and texts, JSON objects, ids and pages."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterator
from typing import Annotated, Any, Generic, TypeVar, Union

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    GetCoreSchemaHandler,
    GetJsonSchemaHandler,
    StringConstraints,
    TypeAdapter,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, PydanticCustomError, core_schema
from typing_extensions import TypeAliasType

from rac_core.text import FORMAT_CLASS, NAME_PATTERN, WHITESPACE_CLASS, name_problem, trim
from rac_core.vocabulary import MAX_INT32

MAX_JSON_DEPTH = 32  # levels of nested objects/arrays a free-form JSON field may have
MAX_JSON_CHARS = 64 * 1024  # characters a free-form JSON field may take as compact JSON


class _Matches:
    """Refuse text that ``pattern`` does not match, saying ``rule`` in words (or what ``explain``
    says of the text), and publish the pattern in the schema, so that a client checks what the
    server checks. The pattern's classes are spelled as escapes (rac_core.text), which every engine
    that reads it takes alike. ``explain(text)``, when given, is asked of every text and refuses
    what it finds wrong even where the pattern matches: the server's rule where it goes past what
    a pattern can say (a format character of a newer Unicode than the pattern's list)."""

    def __init__(self, pattern: str, rule: str, explain: Callable[[str], str | None] | None = None) -> None:
        self.pattern, self.rule, self.explain = pattern, rule, explain
        self._regex = re.compile(pattern)

    def __get_pydantic_core_schema__(self, source: Any, handler: GetCoreSchemaHandler) -> CoreSchema:
        return core_schema.no_info_after_validator_function(self._check, handler(source))

    def __get_pydantic_json_schema__(self, core: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        return {**handler(core), "pattern": self.pattern}

    def _check(self, text: str) -> str:
        words = self.explain(text) if self.explain else None
        if words is None and not self._regex.fullmatch(text):
            words = self.rule
        if words is not None:
            # the words are data, not a format string: a "{" in them must stay as it is
            raise PydanticCustomError("string_pattern_mismatch", "{rule}", {"rule": words, "pattern": self.pattern})
        return text


# The names and texts below are trimmed of rac_core.text's WHITESPACE (a leading BOM too) after
# their length and pattern are checked on the text as sent, which is what the published
# maxLength and pattern describe; "not all whitespace" is in the pattern, with the same set.
# A name: 1-128 characters, no control and no format character (rac_core.text says why), not all
# whitespace, so a client reading the schema knows that " ", "\ufeff" or "a\u200bb" is no name.
# NAME_CHECK: the check and the published pattern of a name, for a path parameter too (where
# ``pattern=NAME_PATTERN`` would go to pydantic's Rust regex, which reads no lookahead).
NAME_CHECK = _Matches(NAME_PATTERN, "must hold a character other than whitespace, and no control or format character",
                      name_problem)
Name = Annotated[str, StringConstraints(min_length=1, max_length=128), NAME_CHECK, AfterValidator(trim)]
# Text without NUL characters, which PostgreSQL refuses in text and JSON alike: free texts, and
# every key and string of a free-form JSON object (the schemas' pattern and the check below).
NO_NUL_PATTERN = r"^[^\x00]*$"
_NO_NUL = re.compile(NO_NUL_PATTERN)
# Free text without NUL characters, at most 10 000 characters.
Text = Annotated[str, StringConstraints(max_length=10_000, pattern=NO_NUL_PATTERN)]
# Text without NUL that shows something: a character other than whitespace and format characters
# (rac_core.text's is_blank, which the repositories ask).
NOT_BLANK_PATTERN = rf"^[^\x00]*[^\x00{WHITESPACE_CLASS}{FORMAT_CLASS}][^\x00]*$"
_NOT_BLANK = _Matches(NOT_BLANK_PATTERN, "must hold a character other than whitespace and format characters, "
                                         "and no NUL character")


def trimmed_text(max_length: int) -> Any:
    """The type of a text that must say something: at most ``max_length`` characters as sent, no
    NUL, not only whitespace and format characters; trimmed."""
    return Annotated[str, StringConstraints(min_length=1, max_length=max_length), _NOT_BLANK, AfterValidator(trim)]


# A non-empty free text.
NonEmptyText = trimmed_text(10_000)


def _integral_number(value: Any) -> Any:
    """``140.0`` as ``140``: JSON has one number type, and JSON Schema's ``integer`` (what the
    OpenAPI document says) is any number whose fraction is zero; ``140.5`` stays refused."""
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return value


# Numbers and flags in request bodies are strict: JSON's own type only (no "3" or true for a
# number, no 0 or "yes" for a flag; an integer is still a valid float, and a number with a zero
# fraction, 140.0, a valid integer, as the schema's "integer" says).
# (the validator after the Field: so the bounds stay on the integer, and the schema's minimum/maximum with them)
_Integral = BeforeValidator(_integral_number)
Id = Annotated[int, Field(strict=True, ge=1, le=MAX_INT32), _Integral]  # ids are INTEGER columns
FrameIndex = Annotated[int, Field(strict=True, ge=0, le=MAX_INT32, description="Frame index, 0-based"), _Integral]
StrictInt = Annotated[int, Field(strict=True), _Integral]
# bounds given to a StrictInt later (``StrictInt | None = Field(None, ge=...)``) would land after
# the validator and vanish from the schema: a bounded optional integer takes one of these
PositiveInt32 = Annotated[int, Field(strict=True, ge=1, le=MAX_INT32), _Integral]
NonNegativeInt32 = Annotated[int, Field(strict=True, ge=0, le=MAX_INT32), _Integral]
StrictFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]  # finite
StrictBool = Annotated[bool, Field(strict=True)]

JsonPath = tuple[str | int, ...]


def _walk(value: Any) -> Iterator[tuple[JsonPath, Any, int, bool]]:
    """Every key and value of a parsed JSON value as ``(path, item, depth, is_key)`` (iterative: a
    deeply nested body must not exhaust the interpreter's stack). A key has the path of its value
    and comes before everything under it."""
    stack: list[tuple[JsonPath, Any, int]] = [((), value, 0)]
    while stack:
        path, item, depth = stack.pop()
        yield path, item, depth, False
        if isinstance(item, dict):
            for k, v in item.items():
                yield (*path, k), k, depth + 1, True  # the key itself, as text
                stack.append(((*path, k), v, depth + 1))
        elif isinstance(item, list | tuple):
            stack.extend(((*path, i), v, depth + 1) for i, v in enumerate(item))


def encodable(text: str) -> bool:
    """Whether ``text`` can be written as UTF-8: JSON can spell lone UTF-16 surrogates
    (``"\\ud800"``), which are no characters and can be neither stored nor echoed back."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def first_unencodable(value: Any) -> tuple[JsonPath, str] | None:
    """``(path, text)`` of the first key or string in a parsed JSON value that :func:`encodable`
    refuses (a key has the path of its value)."""
    for path, item, _, _ in _walk(value):
        if isinstance(item, str) and not encodable(item):
            return path, item
    return None


def format_path(path: JsonPath) -> str:
    """``a.b[2].c`` for a JSON path."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "value"


def _printable(text: str) -> str:
    """``text`` with what cannot be shown or echoed escaped (a NUL as ``\\x00``, a lone surrogate)."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _where(path: JsonPath, is_key: bool) -> str:
    """A bad item's place, for a message: ``training.lr``, or ``the key 'a\\x00' of training``."""
    if not is_key:
        return _printable(format_path(path))
    key = f"the key '{_printable(str(path[-1]))}'"
    return f"{key} of {_printable(format_path(path[:-1]))}" if len(path) > 1 else key


def _check_json(value: dict[str, Any]) -> dict[str, Any]:
    """Refuse a free-form JSON field that would not store or read back well: the rule holds for
    every key and string at every depth, as the schema of :data:`JsonObject` says."""
    for path, item, depth, is_key in _walk(value):
        if depth > MAX_JSON_DEPTH:
            raise ValueError(f"nests deeper than {MAX_JSON_DEPTH} levels (at {_where(path, False)})")
        if isinstance(item, float) and not math.isfinite(item):
            raise ValueError(f"{_where(path, False)} must be a finite number, got {item}")
        if not isinstance(item, str):
            continue
        what = _where(path, is_key)
        if not encodable(item):
            raise ValueError(f"{what} holds text that is not valid Unicode (a lone UTF-16 surrogate)")
        if not _NO_NUL.fullmatch(item):
            raise ValueError(f"{what} holds a NUL character")
    chars = len(json.dumps(value, separators=(",", ":"), ensure_ascii=False))
    if chars > MAX_JSON_CHARS:
        raise ValueError(f"takes {chars} characters as JSON; at most {MAX_JSON_CHARS}")
    return value


class _KeysWithoutNul:
    """JSON Schema of an object whose keys hold no NUL: ``propertyNames`` refuses any other key,
    where pydantic's own ``patternProperties`` would let one through, unchecked."""

    def __get_pydantic_json_schema__(self, core: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        schema = handler(core)
        values = schema.pop("patternProperties")[NO_NUL_PATTERN]
        return {**schema, "propertyNames": {"pattern": NO_NUL_PATTERN}, "additionalProperties": values}


_JsonText = Annotated[str, StringConstraints(pattern=NO_NUL_PATTERN)]
# What a value of a free-form JSON object may be, at any depth. Only the published schema is
# built from it (a component of its own, referring to itself); _check_json enforces the same
# rule without recursion, so that a deeply nested body is refused rather than a stack overflow.
JsonValue = TypeAliasType(
    "JsonValue",
    Union[  # noqa: UP007 (the forward references cannot take the | form)
        None, bool, int, float, _JsonText, list["JsonValue"], Annotated[dict[_JsonText, "JsonValue"], _KeysWithoutNul()]
    ],
)
_JSON_OBJECT_SCHEMA = TypeAdapter(Annotated[dict[_JsonText, JsonValue], _KeysWithoutNul()]).core_schema


class _PublishedAsJsonObject:
    """Publish a ``dict[str, Any]`` field with the schema of an object of :data:`JsonValue`."""

    def __get_pydantic_json_schema__(self, _core: CoreSchema, handler: GetJsonSchemaHandler) -> JsonSchemaValue:
        return handler(_JSON_OBJECT_SCHEMA)


# A free-form JSON object (configs, metrics): finite numbers, no NUL and no lone surrogate in any
# key or string at any depth, at most MAX_JSON_DEPTH levels deep and MAX_JSON_CHARS characters long.
JsonObject = Annotated[
    dict[str, Any],
    AfterValidator(_check_json),
    _PublishedAsJsonObject(),
    Field(description=f"Free-form JSON object: keys and strings at every depth hold no NUL; at most "
                      f"{MAX_JSON_DEPTH} levels deep and {MAX_JSON_CHARS} characters as compact JSON; "
                      "finite numbers only"),
]

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """One page of a list route."""

    items: list[T]
    total: int = Field(description="Items matching the filters, over all pages")
    offset: int = Field(description="Items skipped before this page")
    limit: int = Field(description="Page size asked for")


class PublicModel(BaseModel):
    """Base of the response schemas: built from ORM rows."""

    model_config = ConfigDict(from_attributes=True)
