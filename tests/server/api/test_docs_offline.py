"""/docs and /redoc work without internet: every asset they load is served by this server."""

from __future__ import annotations

import re

import anyio
import httpx
import pytest

# src="..." / href="..." attributes, and the spec URL Swagger UI is told to load
ASSET = re.compile(r"""(?:src|href|spec-url)\s*=\s*["']([^"']+)["']|url:\s*'([^']+)'""")


@pytest.mark.parametrize(("page", "needs"), [("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")])
def test_the_docs_pages_load_only_assets_this_server_serves(app, page, needs):
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://rac.invalid") as c:
            html = await c.get(page)
            assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
            urls = [a or b for a, b in ASSET.findall(html.text)]
            assert any(u.endswith(needs) for u in urls), urls
            assert "/openapi.json" in urls, urls
            assert not re.search(r"https?://|//cdn|fonts\.googleapis", html.text), html.text
            for url in urls:
                assert url.startswith("/") and not url.startswith("//"), url
                asset = await c.get(url)
                assert asset.status_code == 200, url
                if url.endswith(".js"):
                    assert "javascript" in asset.headers["content-type"] and len(asset.content) > 100_000, url
                if url.endswith(".css"):
                    assert asset.headers["content-type"].startswith("text/css"), url
            return html.text

    text = anyio.run(go)
    if page == "/docs":
        assert '"validatorUrl": null' in text  # Swagger UI would otherwise fetch a badge from an online validator
