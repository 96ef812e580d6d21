"""What counts as whitespace around a name or a text, what may not be in a name, in one place.

The API trims names and texts and publishes patterns saying which ones it takes; the repositories
and the CLI refuse the same ones. Each would otherwise use its own engine's idea of whitespace, and
those disagree: ECMA-262's ``\\s`` (what a client checking the OpenAPI document runs) holds U+FEFF,
the byte order mark, which Python's ``str.strip`` and the Rust regex behind pydantic leave alone;
Python's holds U+001C-U+001F, which ECMA's and Rust's do not. A BOM-prefixed ``"\\ufeff"`` was a
name to the server and none to the published pattern. So the set is spelled out here, and both the
patterns (:data:`WHITESPACE_CLASS`) and the trimming (:func:`trim`) are built from it.

Format characters (Unicode's category Cf: U+200B ZERO WIDTH SPACE, U+200C/U+200D the zero width
(non-)joiners, U+2060 WORD JOINER, U+00AD SOFT HYPHEN, the bidi controls U+202A-U+202E and
U+2066-U+2069, U+FEFF ...) are no whitespace to any engine, yet show nothing: ``"\\u200b"`` was a
name that looks empty, ``"al\\u200bice"`` a second user who looks like alice, and a bidi override
makes a name read backwards. The rules:

- A **name** (:data:`NAME_PATTERN`, :func:`name_problem`) holds no control character and no format
  character, and something other than whitespace; the whitespace at its ends, a leading BOM with
  it, is trimmed. A BOM inside a name is refused like any other format character. So is a joiner
  between Persian letters or in an emoji sequence: a name is an identifier people tell apart by
  sight, and two names that show alike must not both exist.
- A **text** (a reason, a path; :func:`is_blank`) must hold something visible, something other than
  whitespace and format characters, and may hold format characters within it (prose needs them).

:data:`FORMAT` is the format characters of the Basic Multilingual Plane, which the patterns spell
as ``\\uXXXX`` escapes in classes. The ones beyond it, :data:`FORMAT_ASTRAL` (the tags, which spell
the subdivision flags of emoji; Egyptian hieroglyph, Kaithi, shorthand and musical layout
controls), cannot go in a class: no escape of a character past U+FFFF reads the same in ECMA-262
with and without its ``u`` flag and in Python (``\\u{E0001}``, ``\\U000E0001`` and surrogate pairs
each mean something else to another engine, and the Rust regex behind JSON Schema validators such
as jsonschema-rs refuses surrogate escapes outright), and in a class without ``u`` such a character
is two separate UTF-16 units. The character itself, unescaped and outside a class, does read
alike: one code point to Python and to ECMA-262 with ``u``, its two UTF-16 units in a row without.
So :data:`NAME_PATTERN` opens with a lookahead that refuses a name holding any of them, spelled as
the characters themselves (the published pattern holds them as they are, invisible), and
:func:`name_problem`, which the API and the repositories ask, refuses every character that
``unicodedata`` calls a format character, a newer Unicode's too. Texts (:func:`is_blank`) still
count only :data:`FORMAT` as showing nothing: a text of nothing but tag characters is not blank.
"""

from __future__ import annotations

import re
import unicodedata

from rac_core.errors import InvalidInput

# Every character that ECMA-262 (WhiteSpace, LineTerminator) or Python's str.isspace calls
# whitespace: the union, so that nothing either side would trim or call blank is missed.
WHITESPACE = (
    "\t\n\x0b\x0c\r\x1c\x1d\x1e\x1f \x85\xa0\u1680"
    + "".join(chr(c) for c in range(0x2000, 0x200B))  # EN QUAD .. HAIR SPACE
    + "\u2028\u2029\u202f\u205f\u3000\ufeff"
)


def _chars(*runs: tuple[int, int]) -> str:
    return "".join(chr(c) for first, last in runs for c in range(first, last + 1))


# Unicode's format characters (general category Cf) of the Basic Multilingual Plane (Unicode 14;
# a test holds them against the interpreter's unicodedata): soft hyphen, Arabic and Syriac marks, the Mongolian vowel
# separator, zero widths and directional marks, bidi embeddings and isolates, word joiner and
# invisible operators, the BOM (also WHITESPACE), interlinear annotation controls.
FORMAT = _chars((0xAD, 0xAD), (0x600, 0x605), (0x61C, 0x61C), (0x6DD, 0x6DD), (0x70F, 0x70F), (0x890, 0x891),
                (0x8E2, 0x8E2), (0x180E, 0x180E), (0x200B, 0x200F), (0x202A, 0x202E), (0x2060, 0x2064),
                (0x2066, 0x206F), (0xFEFF, 0xFEFF), (0xFFF9, 0xFFFB))
# ... and those beyond it (Unicode 14; the same test): Kaithi number signs, Egyptian hieroglyph
# format controls, shorthand format controls, musical symbol beam and tie controls, the language
# tag and the tag characters.
FORMAT_ASTRAL = _chars((0x110BD, 0x110BD), (0x110CD, 0x110CD), (0x13430, 0x13438), (0x1BCA0, 0x1BCA3),
                       (0x1D173, 0x1D17A), (0xE0001, 0xE0001), (0xE0020, 0xE007F))
# C0 and C1 control characters and DEL
CONTROL = _chars((0x00, 0x1F), (0x7F, 0x9F))


def _char_class(chars: str) -> str:
    """The body of a regex character class holding exactly ``chars``, as ``\\uXXXX`` escapes and
    ranges: a spelling that ECMA-262, Python's ``re`` and Rust's ``regex`` all read the same way."""
    points = sorted({ord(c) for c in chars})
    runs: list[tuple[int, int]] = []
    for p in points:
        if runs and p == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], p)
        else:
            runs.append((p, p))
    return "".join(f"\\u{a:04x}" if a == b else f"\\u{a:04x}-\\u{b:04x}" for a, b in runs)


# WHITESPACE as the inside of a regex character class: "[^" + WHITESPACE_CLASS + "]" is one
# character that is not whitespace, in every engine that reads the published patterns.
WHITESPACE_CLASS = _char_class(WHITESPACE)
# FORMAT and CONTROL the same way
FORMAT_CLASS = _char_class(FORMAT)
CONTROL_CLASS = _char_class(CONTROL)

# A name, as sent: whitespace that is no control character (a BOM with it) at either end, which is
# trimmed, around a core that starts and ends with a character other than whitespace and holds no
# control and no format character. 1-128 characters is the API's to say (the schemas' maxLength).
# The lookahead refuses the format characters past U+FFFF, spelled as themselves (the docstring).
_INVISIBLE = CONTROL_CLASS + FORMAT_CLASS
_EDGE = _char_class(set(WHITESPACE) - set(CONTROL))
_VISIBLE = rf"[^{_INVISIBLE}{WHITESPACE_CLASS}]"  # one character that shows
_NO_ASTRAL_FORMAT = r"(?![\s\S]*(?:" + "|".join(FORMAT_ASTRAL) + "))"
NAME_PATTERN = rf"^{_NO_ASTRAL_FORMAT}[{_EDGE}]*{_VISIBLE}(?:[^{_INVISIBLE}]*{_VISIBLE})?[{_EDGE}]*$"
_NAME = re.compile(NAME_PATTERN)
# what a name that NAME_PATTERN refuses is told, after what it holds
NAME_RULE = "a name holds a character other than whitespace, and no control or format character"


def trim(text: str) -> str:
    """``text`` without the :data:`WHITESPACE` at either end (a leading BOM included)."""
    return text.strip(WHITESPACE)


def is_blank(text: str) -> bool:
    """Whether ``text`` shows nothing: it holds nothing but :data:`WHITESPACE` and :data:`FORMAT`
    characters (or nothing at all)."""
    return not text.strip(WHITESPACE + FORMAT)


def _spelled(char: str) -> str:
    """``U+200B ZERO WIDTH SPACE``: a character that cannot be shown, named."""
    name = unicodedata.name(char, "")
    return f"U+{ord(char):04X}" + (f" {name}" if name else "")


def name_problem(text: str) -> str | None:
    """None when ``text``, as sent, is a name (:data:`NAME_PATTERN` matches it, and it holds no
    character of ``unicodedata``'s category Cf once trimmed, past U+FFFF or not, whichever Unicode
    the interpreter has); otherwise what is wrong with it, in words that name the offending
    character (``holds U+200B ZERO WIDTH SPACE, a format character``)."""
    control = next((c for c in text if c in CONTROL), None)
    if control is not None:
        return f"holds {_spelled(control)}, a control character; {NAME_RULE}"
    invisible = next((c for c in trim(text) if unicodedata.category(c) == "Cf"), None)
    if invisible is not None:
        return f"holds {_spelled(invisible)}, a format character, which shows nothing; {NAME_RULE}"
    if _NAME.fullmatch(text):
        return None
    return f"must hold a character other than whitespace; {NAME_RULE}"


def check_name(text: str, field: str = "name") -> None:
    """InvalidInput naming ``field`` when ``text`` is no name (:func:`name_problem`): what the
    repositories ask of every name they store, so that the shell is refused what the API is."""
    problem = name_problem(text)
    if problem is not None:
        raise InvalidInput(f"{field} {problem}", field=field)
