"""The test process's own overheads stay small (tests/conftest.py, frontend.testing).

httpx builds a TLS context per client (the CA bundle parsed: ≈ 35 ms of CPU); the suite's
``httpx.get`` calls and the stack start-up's polling share one default context instead.
"""

from __future__ import annotations

import http.server
import threading

import httpx

import frontend.testing as ft


def test_httpx_clients_share_the_default_tls_context_and_nothing_else():
    a, b = httpx.Client(), httpx.Client()
    unverified = httpx.Client(verify=False)
    try:
        ctx_a = a._transport._pool._ssl_context
        assert ctx_a is b._transport._pool._ssl_context
        assert unverified._transport._pool._ssl_context is not ctx_a  # its own, as before
        assert ctx_a.check_hostname and unverified._transport._pool._ssl_context.verify_mode == 0
    finally:
        for c in (a, b, unverified):
            c.close()


def test_wait_http_polls_with_one_client(monkeypatch):
    """Three refused polls (503), then 200: one client built for all four requests."""
    hits: list[int] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the stdlib's name
            hits.append(1)
            self.send_response(503 if len(hits) <= 3 else 200)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *args):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    built: list[httpx.Client] = []
    real = httpx.Client

    def counting_client(*args, **kw):
        c = real(*args, **kw)
        built.append(c)
        return c

    monkeypatch.setattr(ft.httpx, "Client", counting_client)
    try:
        ft.wait_http(f"http://127.0.0.1:{srv.server_address[1]}/health", timeout=10.0)
    finally:
        srv.shutdown()
        srv.server_close()
    assert len(hits) == 4
    assert len(built) == 1
