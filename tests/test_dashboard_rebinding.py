"""DNS rebinding through the dashboard (issue 20, item 9, the first attack), repeated against
real dashboards on loopback: a page whose DNS name was re-bound to 127.0.0.1 sends
``Host: evil.example:PORT`` and a matching ``Origin``. The dashboard's port refuses it (400)
for its page and its WebSocket handshake, with tokens (the login stack) and without (an
open dashboard, as in loopback development); a foreign Origin with a good Host is refused
too (403). The control requests show that the same handshake with a loopback Host goes
through (101) where it should.
"""

from __future__ import annotations

import base64

import pytest

from frontend.testing import free_port
from tests.helpers import ws_handshake


def _handshake(port: int, host: str, origin: str, cookie: str | None = None) -> str:
    """A raw WebSocket opening handshake of viser's client
    (:func:`tests.helpers.ws_handshake`); the status line answered."""
    sock, answer = ws_handshake(port, host=host, origin=origin, cookie=cookie)
    sock.close()
    return answer.split("\n", 1)[0]


def _page_status(port: int, host: str) -> int:
    import httpx

    return httpx.get(f"http://127.0.0.1:{port}/", headers={"Host": host}, timeout=10).status_code


@pytest.fixture(scope="module")
def open_dashboard():
    """A dashboard without tokens (the API is not needed for the handshake: its login
    state is set to "no tokens", as the probe of a token-less API sets it)."""
    from frontend.app import Dashboard

    d = Dashboard("http://127.0.0.1:9", port=free_port())
    d._login_required = False
    try:
        yield d
    finally:
        d.stop()


def test_open_dashboard_refuses_a_rebound_host(open_dashboard):
    port = open_dashboard.port
    evil = f"evil.example:{port}"
    assert " 400 " in _handshake(port, evil, f"http://{evil}") + " "
    assert _page_status(port, evil) == 400
    # the foreign Origin with a loopback Host: 403; the dashboard's own page: 101
    assert " 403 " in _handshake(port, f"127.0.0.1:{port}", "http://evil.example") + " "
    assert " 101 " in _handshake(port, f"127.0.0.1:{port}", f"http://127.0.0.1:{port}") + " "
    assert " 101 " in _handshake(port, f"localhost:{port}", f"http://localhost:{port}") + " "


def test_login_dashboard_refuses_a_rebound_host_even_logged_in(auth_stack):
    import httpx

    port = int(auth_stack.stack.ui_url.rsplit(":", 1)[1])
    evil = f"evil.example:{port}"
    basic = base64.b64encode(f"oscar:{auth_stack.tokens['oscar']}".encode()).decode()
    r = httpx.get(auth_stack.stack.ui_url + "/login", headers={"Authorization": f"Basic {basic}"})
    assert r.status_code == 200, r.text
    cookie = "afmtune_session=" + r.cookies["afmtune_session"]
    assert " 400 " in _handshake(port, evil, f"http://{evil}", cookie) + " "
    assert _page_status(port, evil) == 400
    good = f"127.0.0.1:{port}"
    assert " 403 " in _handshake(port, good, f"http://{good}") + " "  # no login: refused
    assert " 101 " in _handshake(port, good, f"http://{good}", cookie) + " "


def test_log_out_closes_the_sessions_websockets(auth_stack):
    """A second tab of a browser that logs out does not go on watching."""
    import httpx
    import viser
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    ui = auth_stack.stack.ui_url
    basic = base64.b64encode(f"olga:{auth_stack.tokens['olga']}".encode()).decode()
    r = httpx.get(ui + "/login", headers={"Authorization": f"Basic {basic}"})
    cookie = {"Cookie": "afmtune_session=" + r.cookies["afmtune_session"]}
    with connect(
        ui.replace("http://", "ws://"),
        additional_headers=cookie,
        origin=ui,
        subprotocols=[f"viser-v{viser.__version__}"],
        open_timeout=10,
    ) as ws:
        ws.recv(timeout=10)  # the GUI's replay: the tab is live
        out = httpx.get(ui + "/logout", headers=cookie)
        assert out.status_code == 303 and "Max-Age=0" in out.headers["set-cookie"]
        with pytest.raises(ConnectionClosed):
            for _ in range(100_000):  # drain the replay until the server closes
                ws.recv(timeout=10)
        assert ws.close_code == 1008
    assert " 403 " in _handshake(int(ui.rsplit(":", 1)[1]), ui[7:], ui, cookie["Cookie"]) + " "
