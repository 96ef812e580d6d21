"""Without Chromium the browser tests skip on a workstation but fail in CI (.ci/run sets RAC_REQUIRE_BROWSER)."""

from __future__ import annotations

import pytest

from tests.webui.conftest import REQUIRE_BROWSER_ENV, without_chromium


def test_a_missing_chromium_skips_the_browser_tests_by_default(monkeypatch):
    monkeypatch.delenv(REQUIRE_BROWSER_ENV, raising=False)
    with pytest.raises(pytest.skip.Exception, match="Chromium is not installed"):
        without_chromium()


def test_a_missing_chromium_fails_them_where_the_browser_is_required(monkeypatch):
    monkeypatch.setenv(REQUIRE_BROWSER_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match="must run"):
        without_chromium()


def test_ci_requires_the_browser():
    from pathlib import Path

    ci = (Path(__file__).resolve().parents[2] / ".ci" / "run").read_text()
    assert f"export {REQUIRE_BROWSER_ENV}=1" in ci
