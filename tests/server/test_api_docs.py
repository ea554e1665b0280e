"""``/docs`` works offline: the page and every asset it loads come from the server itself."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient


def test_docs_page_loads_only_assets_the_server_serves(client: TestClient) -> None:
    page = client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r"""(?:src|href)=["']([^"']+)["']""", page.text)
    urls += re.findall(r"""url: *["']([^"']+)["']""", page.text)  # the OpenAPI document
    assert any(u.endswith("swagger-ui-bundle.js") for u in urls), urls
    assert any(u.endswith("openapi.json") for u in urls), urls
    for url in urls:
        # no scheme, no host: nothing is fetched from anywhere but this server
        assert url.startswith("/") and not url.startswith("//"), url
        asset = client.get(url)
        assert asset.status_code == 200, url
        assert asset.content, url


def test_no_redoc_from_a_cdn(client: TestClient) -> None:
    assert client.get("/redoc").status_code == 404
