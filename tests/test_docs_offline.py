"""/docs and /redoc make no request off the machine (issue 19, item 7).

The pages reference only this server's paths; the ReDoc bundle served here no longer names
its CDN logo; both pages carry a Content-Security-Policy of this server only; and in
Chromium, with every other host blocked, both render completely without one blocked request.
"""

from __future__ import annotations

import re
import threading
import time

import pytest
from fastapi.testclient import TestClient

from server.docs_offline import DOCS_CSP, REDOC_LOGO_CDN
from server.testing import make_app


def _app_with_its_document(data_dir):
    """The app, its API document built (in-process, once): the pages' /openapi.json reads
    are then the cached document, and the heavy-read lane (server.heavyreads) does not
    space the next read by three times a first build — the pages and their answers are the
    same either way."""
    app = make_app(data_dir)
    assert app.openapi()["paths"]
    return app


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with TestClient(_app_with_its_document(tmp_path_factory.mktemp("docs"))) as c:
        yield c


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_pages_reference_only_local_urls(client, page):
    r = client.get(page)
    assert r.status_code == 200
    assert r.headers["content-security-policy"] == DOCS_CSP
    assert "default-src 'self'" in DOCS_CSP and "http" not in DOCS_CSP
    urls = re.findall(r"""(?:src|href|url|spec-url)\s*[=:]\s*["']([^"']+)["']""", r.text)
    assert urls, page
    for u in urls:
        assert u.startswith("/") and not u.startswith("//"), (page, u)
        assert client.get(u).status_code == 200, (page, u)
    assert not re.search(r"https?://|//[a-z]", r.text.replace("<!--", "").lower()), page


def test_the_redoc_bundle_names_no_cdn(client):
    js = client.get("/docs-assets/redoc.standalone.js")
    assert js.status_code == 200 and b"Redoc" in js.content
    assert REDOC_LOGO_CDN.encode() not in js.content
    assert b"cdn.redoc.ly" not in js.content


def test_swagger_ui_has_no_online_validator(client):
    assert '"validatorUrl": null' in client.get("/docs").text


@pytest.fixture(scope="module")
def live_app(tmp_path_factory):
    return _app_with_its_document(tmp_path_factory.mktemp("docs-live"))


@pytest.fixture(scope="module")
def api_url(live_app):
    """The app on a loopback port (uvicorn in a thread)."""
    import uvicorn

    from frontend.testing import free_port

    port = free_port()
    app = live_app
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    t.join(10)


SWAGGER_VIEWPORT = {"width": 1280, "height": 1000}


@pytest.fixture(scope="module")
def docs_page(api_url):
    """One Chromium page on ``/docs`` for the module's browser tests, every host but this
    server's blocked from its first request on: yields (page, blocked URLs, CSP console
    violations), both lists gathered over every test that uses the page. The Swagger page is
    loaded (and its screenshot taken) once: a second load cost a browser context, Swagger's
    whole render and a second /openapi.json (which the heavy-read lane spaces out)."""
    from frontend.testing import ARTIFACTS_DIR, chromium, require_browser

    require_browser()
    ARTIFACTS_DIR.mkdir(exist_ok=True)
    with chromium() as browser:
        ctx = browser.new_context(viewport=SWAGGER_VIEWPORT)
        blocked: list[str] = []
        violations: list[str] = []

        def route(r):
            url = r.request.url
            host = url.split("/")[2].split(":")[0] if "://" in url else ""
            if url.startswith(("data:", "blob:")) or host == "127.0.0.1":
                r.continue_()
            else:
                blocked.append(url)
                r.abort()

        ctx.route("**/*", route)
        try:
            pg = ctx.new_page()
            pg.on(
                "console",
                lambda m: (
                    violations.append(m.text) if "Content Security Policy" in m.text else None
                ),
            )
            _open_swagger(pg, api_url)
            pg.screenshot(path=str(ARTIFACTS_DIR / "docs-offline-swagger.png"))
            yield pg, blocked, violations
        finally:
            ctx.close()


def _open_swagger(pg, api_url: str) -> None:
    """``/docs`` in ``pg`` (unless it is there), once its operations are drawn."""
    if not pg.url.endswith("/docs"):
        pg.goto(f"{api_url}/docs")
    pg.locator(".opblock").first.wait_for(timeout=30_000)


@pytest.mark.browser
def test_swagger_try_it_out_bodies_are_the_examples(docs_page, api_url, live_app):
    """For a JSON write operation of every tag, the body Swagger's "Try it out" shows is
    the first request example (which tests/test_openapi_examples.py proves accepted); and executing
    POST /autotune's as it stands gets 202 (the stub tuner: the request is checked as for a
    real tune). (Before the render test: both use one page, and that one leaves /docs.)"""
    import json

    from frontend.testing import ARTIFACTS_DIR
    from server.autotune_jobs import AutotuneJobs

    live_app.state.autotune_jobs = AutotuneJobs(
        publish=live_app.state.hub.publish, runner="server.autotune_jobs:stub_tune"
    )
    schema = live_app.openapi()
    ops = [
        (op["tags"][0], op["operationId"], method, path, content["application/json"])
        for path, item in schema["paths"].items()
        for method, op in item.items()
        if method in ("put", "post", "patch")
        and "application/json" in (content := op.get("requestBody", {}).get("content", {}))
    ]
    assert len(ops) >= 12
    # Swagger UI's choice (the first example) is one mechanism for every operation, and
    # tests/test_openapi_examples.py checks every operation's examples in the schema: walk
    # one operation per tag, and POST /autotune (executed) — 10 of 20 today, ~25 s less
    walked: set[str] = set()
    ops = [
        o
        for o in ops
        if (o[3].endswith("/autotune") and o[2] == "post")
        or (o[0] not in walked and not walked.add(o[0]))
    ]
    shown: dict[str, object] = {}
    pg = docs_page[0]
    _open_swagger(pg, api_url)
    for tag, op_id, method, path, _content in ops:
        block = pg.locator(f"#operations-{tag}-{op_id}")
        block.locator(".opblock-summary").first.click()
        block.locator(".try-out__btn").click()
        text = block.locator("textarea.body-param__text")
        text.wait_for(timeout=10_000)
        shown[f"{method} {path}"] = json.loads(text.input_value())
        if path.endswith("/autotune") and method == "post":
            block.locator(".execute").click()
            status = block.locator(".live-responses-table tr.response .response-col_status").first
            status.wait_for(timeout=30_000)
            assert status.inner_text().strip().startswith("202"), status.inner_text()
            block.screenshot(path=str(ARTIFACTS_DIR / "docs-try-it-out-autotune.png"))
    for _tag, _op_id, method, path, content in ops:
        first = next(iter(content["examples"].values()))["value"]
        assert shown[f"{method} {path}"] == first, (method, path)


@pytest.mark.browser
def test_docs_render_in_chromium_with_every_other_host_blocked(docs_page, api_url):
    """/docs (drawn by the module's page, blocked from its first request) and /redoc render
    completely, with no request off the machine and no CSP violation in either, nor in
    anything the other browser test did on the page."""
    from frontend.testing import ARTIFACTS_DIR

    pg, blocked, violations = docs_page
    _open_swagger(pg, api_url)
    assert pg.locator(".opblock").count() > 20
    pg.goto(f"{api_url}/redoc")
    pg.locator("h1", has_text="AFMTune API").first.wait_for(timeout=30_000)
    pg.get_by_text("API docs by Redocly").first.wait_for(state="attached")
    pg.screenshot(path=str(ARTIFACTS_DIR / "docs-offline-redoc.png"))
    assert blocked == [], blocked
    assert violations == [], violations
