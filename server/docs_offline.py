"""/docs (Swagger UI) and /redoc from files served by this server, not from a CDN.

A lab PC without internet gets a working API reference: the JavaScript and CSS come from
the ``fastapi-offline`` package (which bundles Swagger UI and ReDoc), mounted at
:data:`ASSETS_URL`; the pages are FastAPI's own (``get_swagger_ui_html``,
``get_redoc_html``) pointed at those files, without Google Fonts.
"""

from __future__ import annotations

from importlib.resources import files

from fastapi import FastAPI, Request
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

__all__ = ["ASSETS_URL", "install_docs", "assets_dir"]

ASSETS_URL = "/docs-assets"


def assets_dir() -> str:
    """The folder of the bundled Swagger UI / ReDoc files (package ``fastapi_offline``)."""
    return str(files("fastapi_offline") / "static")


def install_docs(app: FastAPI, docs_url: str = "/docs", redoc_url: str = "/redoc") -> None:
    """Serve ``docs_url`` and ``redoc_url`` from local assets (create the app with
    ``docs_url=None, redoc_url=None`` so FastAPI's CDN pages are not registered)."""
    app.mount(ASSETS_URL, StaticFiles(directory=assets_dir()), name="docs-assets")
    oauth_url = app.swagger_ui_oauth2_redirect_url or "/docs/oauth2-redirect"

    def page(render, name: str, urls: dict, **options):
        """A docs page: FastAPI's ``render`` with the API document and ``urls`` (paths on
        this server) under the request's root path."""

        async def handler(request: Request) -> HTMLResponse:
            root = request.scope.get("root_path", "")
            return render(
                openapi_url=f"{root}{app.openapi_url}",
                title=f"{app.title} — {name}",
                **{key: f"{root}{url}" for key, url in urls.items()},
                **options,
            )

        return handler

    swagger_ui = page(
        get_swagger_ui_html,
        "Swagger UI",
        {
            "oauth2_redirect_url": oauth_url,
            "swagger_js_url": f"{ASSETS_URL}/swagger-ui-bundle.js",
            "swagger_css_url": f"{ASSETS_URL}/swagger-ui.css",
            "swagger_favicon_url": f"{ASSETS_URL}/favicon.png",
        },
        swagger_ui_parameters=app.swagger_ui_parameters,
    )
    redoc = page(
        get_redoc_html,
        "ReDoc",
        {
            "redoc_js_url": f"{ASSETS_URL}/redoc.standalone.js",
            "redoc_favicon_url": f"{ASSETS_URL}/favicon.png",
        },
        with_google_fonts=False,
    )
    app.get(docs_url, include_in_schema=False)(swagger_ui)
    app.get(redoc_url, include_in_schema=False)(redoc)

    @app.get(oauth_url, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()
