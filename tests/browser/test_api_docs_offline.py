"""``/docs`` in a real browser with every request off 127.0.0.1 refused: Swagger UI renders
the PIKE API from the assets the server itself serves (robot labs are often offline)."""

from __future__ import annotations

from typing import Any

from tests.browser.conftest import Watch
from tests.server.conftest import ThreadServer


def test_docs_render_the_api_with_no_request_leaving_the_host(
        page: tuple[Any, Watch], server: ThreadServer) -> None:
    from playwright.sync_api import expect

    p, watch = page
    p.goto(server.url + "/docs")
    # the title comes from the OpenAPI document, so the UI loaded and read it
    expect(p.locator(".swagger-ui .info .title")).to_contain_text("PIKE")
    expect(p.locator(".opblock-tag", has_text="places").first).to_be_visible()
    assert watch.blocked == [], watch.blocked
    assert any(u.endswith("/docs/assets/swagger-ui-bundle.js") for u in watch.requests)
    assert watch.console_errors == [], watch.console_errors
