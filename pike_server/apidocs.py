"""The API's docs page at ``/docs``: Swagger UI from the assets installed with the project
(the ``swagger-ui-py`` distribution), so the page works where the internet is not reachable,
as in many robot labs. ReDoc, which FastAPI would load from a CDN, is switched off."""

from __future__ import annotations

from importlib import resources

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

#: where the Swagger UI assets are served
ASSETS = "/docs/assets"


def install_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI over ``app.openapi_url``) with every asset served by the app."""
    static = resources.files("swagger_ui").joinpath("static")
    app.mount(ASSETS, StaticFiles(directory=str(static)), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"

    def docs() -> HTMLResponse:
        """The interactive API reference."""
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{app.title} API",
            swagger_js_url=f"{ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS}/favicon-32x32.png",
        )

    app.add_api_route("/docs", docs, methods=["GET"], include_in_schema=False,
                      response_class=HTMLResponse)
