"""rac_core.text: one set of whitespace, read alike by Python, by ECMA-262 (what a client checking
the OpenAPI document runs) and by the trimming, so that a BOM is whitespace to all of them; and the
rule for names, which refuses every control and format character, the invisible ones."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import unicodedata

import pytest

from rac_core.errors import InvalidInput
from rac_core.text import (
    CONTROL,
    FORMAT,
    FORMAT_ASTRAL,
    FORMAT_CLASS,
    NAME_PATTERN,
    WHITESPACE,
    WHITESPACE_CLASS,
    check_name,
    is_blank,
    name_problem,
    trim,
)

PYTHON_SPACES = {chr(c) for c in range(sys.maxunicode + 1) if chr(c).isspace()}

# every code point that ECMA-262's \s matches, and every one that the class WHITESPACE_CLASS matches
ECMA = r"""
const cls = new RegExp("^[" + process.argv[1] + "]$", "u");
const spaces = [], inClass = [];
for (let c = 0; c <= 0x10ffff; c++) {
  if (c >= 0xd800 && c < 0xe000) continue;
  const s = String.fromCodePoint(c);
  if (/^\s$/u.test(s)) spaces.push(c);
  if (cls.test(s)) inClass.push(c);
}
console.log(JSON.stringify({spaces, inClass}));
"""


def test_whitespace_is_what_python_or_ecma_262_calls_whitespace():
    assert PYTHON_SPACES <= set(WHITESPACE) and "\ufeff" in WHITESPACE
    assert set(WHITESPACE) - PYTHON_SPACES == {"\ufeff"}  # the one ECMA-262 adds


@pytest.mark.skipif(shutil.which("node") is None, reason="node runs ECMA-262's regular expressions")
def test_ecma_262_reads_the_class_as_exactly_the_set_and_its_own_whitespace_within_it():
    out = subprocess.run(["node", "-e", ECMA, WHITESPACE_CLASS], capture_output=True, text=True, check=True,
                         timeout=120).stdout
    found = json.loads(out)
    assert {chr(c) for c in found["inClass"]} == set(WHITESPACE)
    assert {chr(c) for c in found["spaces"]} <= set(WHITESPACE)


@pytest.mark.skipif(shutil.which("node") is None, reason="node runs ECMA-262's regular expressions")
def test_ecma_262_reads_the_format_class_as_exactly_the_format_characters():
    out = subprocess.run(["node", "-e", ECMA, FORMAT_CLASS], capture_output=True, text=True, check=True,
                         timeout=120).stdout
    assert {chr(c) for c in json.loads(out)["inClass"]} == set(FORMAT)


@pytest.mark.parametrize(("chars", "cls"), [(WHITESPACE, WHITESPACE_CLASS), (FORMAT, FORMAT_CLASS)])
def test_python_reads_the_class_as_exactly_the_set(chars, cls):
    one = re.compile(f"[{cls}]")
    assert {chr(c) for c in range(sys.maxunicode + 1) if one.fullmatch(chr(c))} == set(chars)


CF = {chr(c) for c in range(sys.maxunicode + 1) if unicodedata.category(chr(c)) == "Cf"}


def test_format_and_format_astral_are_every_format_character_in_and_past_the_plane():
    assert set(FORMAT) == {c for c in CF if ord(c) <= 0xFFFF}
    assert set(FORMAT_ASTRAL) == {c for c in CF if ord(c) > 0xFFFF}
    assert {"\u200b", "\u200c", "\u200d", "\u2060", "\ufeff", "\xad", "\u202e", "\u2066", "\u2069"} <= set(FORMAT)
    assert {"\U000e0001", "\U000e0041", "\U000e007f", "\U000110bd", "\U0001d173"} <= set(FORMAT_ASTRAL)
    # the tags past the plane are refused too, the ones that spell a subdivision flag included
    problem = name_problem("flag \U0001f3f4\U000e0067\U000e0062\U000e007f")
    assert problem is not None and "holds U+E0067 TAG LATIN SMALL LETTER G, a format character" in problem


def test_trim_takes_a_bom_and_other_odd_whitespace_off_the_ends_only():
    assert trim("\ufeff shirt hanging\u3000\u2028") == "shirt hanging"
    assert trim("a\ufeffb") == "a\ufeffb"
    assert trim("\x1c\x85a") == "a"  # what str.strip takes off, trim does too


def test_blank_is_nothing_but_whitespace_and_format_characters():
    assert is_blank("") and is_blank("\ufeff") and is_blank(" \u00a0\u2000\t")
    # a zero-width space is a format character, not whitespace, to Python and ECMA-262 alike: it
    # shows nothing all the same
    assert is_blank("\u200b") and is_blank(" \u200d\u2060\u00ad\u202e ")
    assert not is_blank("\ufeffa") and not is_blank("\u200bnote")
    assert trim("\u200ba ") == "\u200ba"  # format characters are no whitespace to trim


def _is_name_by_the_rule(text: str) -> bool:
    """The docstring's rule, written out without a regular expression: no control character, and
    once the whitespace at the ends is trimmed, something left and no format character in it."""
    core = trim(text)
    return not any(c in CONTROL for c in text) and bool(core) and not any(c in CF for c in core)


# every control, format and whitespace character of the plane and one in 97 of the rest, alone,
# at either end and inside a name
_SWEEP = [c for c in map(chr, range(0x10000)) if not 0xD800 <= ord(c) < 0xE000
          and (c in CONTROL or c in FORMAT or c in WHITESPACE or ord(c) % 97 == 0)]


def test_the_name_pattern_is_the_rule_for_every_character():
    pattern = re.compile(NAME_PATTERN)
    disagree = [form for c in _SWEEP for form in (c, c + "a", "a" + c, "a" + c + "b", c + "a" + c)
                if bool(pattern.fullmatch(form)) != _is_name_by_the_rule(form)
                or (name_problem(form) is None) != _is_name_by_the_rule(form)]
    assert not disagree, [ascii(t) for t in disagree[:10]]
    assert all(not pattern.fullmatch(f"a{c}b") for c in FORMAT)  # none inside a name, a BOM included


# every format character past the plane, the characters next to each run of them, and one in 997
# of the rest of the planes past the first (emoji among them), alone, at either end and inside
_ASTRAL = sorted(set(FORMAT_ASTRAL)
                 | {chr(ord(c) + d) for c in FORMAT_ASTRAL for d in (-1, 1)}
                 | {chr(c) for c in range(0x10000, sys.maxunicode + 1, 997)}
                 | {"\U0001f916", "\U0001f3f4", "\U0001f469"})
_ASTRAL_FORMS = [form for c in _ASTRAL for form in (c, c + "a", "a" + c, "a" + c + "b", "\U0001f916" + c)]
_ECMA_BOTH = r"""
const texts = JSON.parse(require("fs").readFileSync(0, "utf8"));
const out = {};
for (const flags of ["", "u"]) {
  const pattern = new RegExp(process.argv[1], flags);
  out[flags || "none"] = texts.map((t) => pattern.test(t));
}
console.log(JSON.stringify(out));
"""


def test_the_name_pattern_refuses_format_characters_past_the_plane_in_python():
    pattern = re.compile(NAME_PATTERN)
    disagree = [form for form in _ASTRAL_FORMS
                if bool(pattern.fullmatch(form)) != _is_name_by_the_rule(form) or
                (name_problem(form) is None) != _is_name_by_the_rule(form)]
    assert not disagree, [ascii(t) for t in disagree[:10]]
    assert not any(pattern.fullmatch(f"a{c}b") for c in FORMAT_ASTRAL)
    assert pattern.fullmatch("\U0001f916 bot") and pattern.fullmatch("a\U000e0100b")  # a variation selector: Mn


@pytest.mark.skipif(shutil.which("node") is None, reason="node runs ECMA-262's regular expressions")
def test_ecma_262_reads_the_name_pattern_past_the_plane_as_the_rule_with_and_without_u():
    """Without ``u`` a character past U+FFFF is two UTF-16 units, with it one code point: the
    pattern refuses the format characters and takes the rest either way."""
    out = subprocess.run(["node", "-e", _ECMA_BOTH, NAME_PATTERN], input=json.dumps(_ASTRAL_FORMS),
                         capture_output=True, text=True, check=True, timeout=120).stdout
    verdicts = json.loads(out)
    for flags in ("none", "u"):
        disagree = [t for t, e in zip(_ASTRAL_FORMS, verdicts[flags], strict=True) if e != _is_name_by_the_rule(t)]
        assert not disagree, (flags, [ascii(t) for t in disagree[:10]])


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("\u200b", "holds U+200B ZERO WIDTH SPACE, a format character"),
        ("al\U000e0041ice", "holds U+E0041 TAG LATIN CAPITAL LETTER A, a format character"),
        ("\U0001d173bar", "holds U+1D173 MUSICAL SYMBOL BEGIN BEAM"),
        ("al\u200bice", "holds U+200B ZERO WIDTH SPACE"),
        ("\ufeffshirt\ufeffhanging", "holds U+FEFF ZERO WIDTH NO-BREAK SPACE"),
        ("\u202eevil", "holds U+202E RIGHT-TO-LEFT OVERRIDE"),
        ("co\u00adop", "holds U+00AD SOFT HYPHEN"),
        ("\U0001f469\u200d\U0001f52c", "holds U+200D ZERO WIDTH JOINER"),
        ("a\nb", "holds U+000A, a control character"),
        (" \u3000\ufeff", "must hold a character other than whitespace"),
    ],
)
def test_a_name_problem_names_the_character(text, words):
    problem = name_problem(text)
    assert problem is not None and words in problem, problem
    with pytest.raises(InvalidInput, match=f"^station {re.escape(words)}") as refused:
        check_name(text, "station")
    assert refused.value.context == {"field": "station"}


def test_names_with_whitespace_at_their_ends_a_bom_too_are_names():
    for text in ("shirt hanging", "\ufeffshirt\u3000", " a ", "Zoë", "\u0645\u0631\u06cc\u0645", "\U0001f916 bot"):
        assert name_problem(text) is None, ascii(text)
        check_name(text)
