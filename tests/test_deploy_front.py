"""The front that docker-compose.yml ships (``deploy/nginx.conf.template``, README § "The
front"), rendered as compose renders it (its variables from the compose file, only the
listen addresses and upstreams moved to loopback ports: :mod:`bench._front`) and served on
loopback in front of a real API server and a real dashboard with tokens, as compose runs
them (``AFM_TRUSTED_PROXIES`` = the front's address, here 127.0.0.1).

nginx accepts the file (plain and with the TLS include); one client address holds at most 32
connections through it (the 33rd request gets 429 at once while 32 slow readers hold
theirs) while another address's /health still answers; the server behind it sees the
client's address, not one it claims; through it the dashboard's login sets its cookie, its
page and its WebSocket pass the Host/Origin checks for the browser's own page (and refuse a
re-bound Host), and the dashboard counts that WebSocket against the real client's address,
not the front's. The nginx tests skip where nginx is not installed (``apt-get install
nginx``). And the server's own per-address cap spares a trusted proxy: every client behind
it shares its address, so the cap would reset the proxy's connections, /health's among them.
"""

from __future__ import annotations

import base64
import os
import shutil
import socket
import subprocess

import httpx
import pytest

from bench._front import CONF, loopback_config, nginx_front, nginx_missing
from frontend.testing import free_port
from server.httpserver import uvicorn_options
from server.testing import make_app
from tests.helpers import serving_app, wait_until, ws_handshake

# skipped where nginx is not installed, except in CI (.ci/run installs it): there a
# missing nginx must fail, not hide the tests
needs_nginx = pytest.mark.skipif(
    nginx_missing() is not None and not os.environ.get("CI"), reason=str(nginx_missing())
)

BUNDLE = b"GET /docs-assets/swagger-ui-bundle.js HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
API_TOKEN = "front-test-admin-token-0123456789"
PROXY = ["127.0.0.1/32"]  # nginx reaches the servers from 127.0.0.1 here


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    """(app, API front port, dashboard front port, dashboard, oscar's token): an API with a
    users file and AFM_API_TOKEN, a dashboard, both trusting the proxy, behind nginx."""
    from frontend.app import Dashboard
    from server.users import add_user

    data = tmp_path_factory.mktemp("front")
    oscar = add_user(data, "oscar", "operator")[1]
    app = make_app(data, api_token=API_TOKEN, trusted_proxies=PROXY)
    opts = uvicorn_options(4096, trusted_proxies=PROXY)
    with serving_app(app, **opts) as (port, _):
        dash = Dashboard(
            f"http://127.0.0.1:{port}", port=free_port(), token=API_TOKEN, trusted_proxies=PROXY
        ).start()
        try:
            with nginx_front(port, dash.port) as (api_port, ui_port):
                yield app, api_port, ui_port, dash, oscar
        finally:
            dash.stop()


@needs_nginx
@pytest.mark.parametrize("tls", [False, True], ids=["plain", "tls"])
def test_nginx_accepts_the_shipped_file(tmp_path, tls):
    text = CONF.read_text()
    for directive in (
        "limit_conn afm_conn 32;",
        "limit_req zone=afm_req burst=40 nodelay;",
        "proxy_set_header X-Forwarded-For $remote_addr;",
        "proxy_set_header X-Forwarded-Proto $scheme;",
        "proxy_set_header Host $http_host;",
        "send_timeout 10s;",
    ):
        assert directive in text, directive
    if tls:  # the optional include with a certificate (deploy/tls.conf.example's lines)
        if shutil.which("openssl") is None:
            pytest.skip("openssl is not installed")
        key, crt = tmp_path / "privkey.pem", tmp_path / "fullchain.pem"
        subprocess.run(
            ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
             "-subj", "/CN=afm.lab.example", "-keyout", str(key), "-out", str(crt)],
            check=True, capture_output=True,
        )  # fmt: skip
        example = (CONF.parent / "tls.conf.example").read_text()
        example = example.replace("/etc/ssl/afmtune/", f"{tmp_path}/")
        (tmp_path / "afmtune-tls.conf").write_text(example)
    conf = tmp_path / "nginx.conf"
    conf.write_text(
        loopback_config(
            text, api_port=8000, ui_port=8080, listen_api=18443, listen_ui=18444,
            prefix=tmp_path, tls=tls,
        )
    )  # fmt: skip
    r = subprocess.run(
        ["nginx", "-t", "-p", str(tmp_path), "-c", str(conf)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    if not tls:  # without the include's certificate an ssl listen is refused: it is used
        bad = loopback_config(
            text, api_port=8000, ui_port=8080, listen_api=18443, listen_ui=18444,
            prefix=tmp_path, tls=True,
        )  # fmt: skip
        conf.write_text(bad)
        r = subprocess.run(
            ["nginx", "-t", "-p", str(tmp_path), "-c", str(conf)], capture_output=True, text=True
        )
        assert r.returncode != 0 and "ssl_certificate" in r.stderr, r.stderr


def _slow_reader(port: int, source: str) -> socket.socket:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.bind((source, 0))
    s.settimeout(5)
    s.connect(("127.0.0.1", port))
    s.sendall(BUNDLE)
    return s


@needs_nginx
def test_one_address_holds_32_connections_and_others_still_get_health(front):
    port = front[1]
    held = [_slow_reader(port, "127.0.0.2") for _ in range(33)]  # bounded: the cap + 1
    try:
        statuses = []
        for s in held:  # nginx takes them in any order: count, don't rely on which
            statuses.append(s.recv(12)[9:12])
        assert sorted(statuses) == [b"200"] * 32 + [b"429"], statuses
        with httpx.Client(transport=httpx.HTTPTransport(local_address="127.0.0.3")) as c:
            r = c.get(f"http://127.0.0.1:{port}/api/v1/health", timeout=10)
        assert r.status_code == 200, r.text
    finally:
        for s in held:
            s.close()


@needs_nginx
def test_the_server_sees_the_peer_not_a_claimed_address(front):
    port = front[1]
    with httpx.Client(
        transport=httpx.HTTPTransport(local_address="127.0.0.4"),
        headers={"Authorization": f"Bearer {API_TOKEN}"},
    ) as c:
        r = c.patch(
            f"http://127.0.0.1:{port}/api/v1/scan",
            json={"seed": 7},
            headers={"X-Forwarded-For": "203.0.113.9"},
            timeout=10,
        )
        assert r.status_code == 200, r.text
        entry = c.get(f"http://127.0.0.1:{port}/api/v1/audit?limit=1", timeout=10).json()
    assert "127.0.0.4" in str(entry["entries"][0]) and "203.0.113.9" not in str(entry), entry


@needs_nginx
def test_through_the_front_health_login_page_and_websocket(front):
    """What a browser at http://localhost:8080 gets through compose's front."""
    _app, api_port, ui_port, dash, oscar = front
    ui = f"http://127.0.0.1:{ui_port}"
    client = "127.0.0.6"
    with httpx.Client(transport=httpx.HTTPTransport(local_address=client), timeout=10) as c:
        assert c.get(f"http://127.0.0.1:{api_port}/api/v1/health").status_code == 200
        host = {"Host": f"localhost:{ui_port}"}  # the name the browser used, port included
        page = c.get(ui + "/", headers=host)
        assert page.status_code == 200 and "log in" in page.text, page.text[:300]
        basic = base64.b64encode(f"oscar:{oscar}".encode()).decode()
        r = c.get(ui + "/login", headers={**host, "Authorization": f"Basic {basic}"})
        assert r.status_code == 200, r.text
        set_cookie = r.headers["set-cookie"]
        assert set_cookie.startswith("afmtune_session=") and "HttpOnly" in set_cookie
        assert "SameSite=Strict" in set_cookie and "Secure" not in set_cookie  # plain http
        cookie = set_cookie.split(";", 1)[0]
        page = c.get(ui + "/", headers={**host, "Cookie": cookie})
        assert page.status_code == 200 and "log in" not in page.text, page.text[:300]
        # a re-bound name through the front is still refused by the dashboard
        evil = c.get(ui + "/", headers={"Host": f"evil.example:{ui_port}", "Cookie": cookie})
        assert evil.status_code == 400, evil.text
    s, answer = ws_handshake(
        ui_port, source=client, host=f"localhost:{ui_port}", cookie=cookie
    )  # Origin: http://localhost:PORT, the page's own
    try:
        assert answer.startswith("HTTP/1.1 101"), answer
        # the dashboard counts the WebSocket against the client the front names, not
        # against the front (127.0.0.1)
        assert wait_until(lambda: dash.ws_cap.open_count(client) == 1, 10)
        assert dash.ws_cap.open_count("127.0.0.1") == 0
    finally:
        s.close()
    assert wait_until(lambda: dash.ws_cap.open_count(client) == 0, 10)
    s, answer = ws_handshake(ui_port, source=client, host=f"evil.example:{ui_port}", cookie=cookie)
    s.close()
    assert answer.startswith("HTTP/1.1 400"), answer


async def _ok_app(scope, receive, send):
    if scope["type"] != "http":
        return
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


def test_the_per_address_cap_spares_a_trusted_proxy():
    opts = uvicorn_options(64, max_connections_per_address=4, trusted_proxies=["127.0.0.1/32"])
    with serving_app(_ok_app, lifespan="off", **opts) as (port, _):
        sockets = []
        try:
            for source in ("127.0.0.1", "127.0.0.5"):  # the proxy, then a client
                for _ in range(6):  # bounded: 2 past the cap of 4
                    s = socket.socket()
                    s.bind((source, 0))
                    s.settimeout(5)
                    s.connect(("127.0.0.1", port))
                    sockets.append((source, s))
            import time

            time.sleep(0.3)  # the server's side of the connections is made
            evicted = {src: 0 for src in ("127.0.0.1", "127.0.0.5")}
            for src, s in sockets:
                s.setblocking(False)
                try:
                    data = s.recv(64)
                except BlockingIOError:
                    continue  # still open, nothing sent: not evicted
                if data.startswith(b"HTTP/1.1 503"):
                    evicted[src] += 1
            assert evicted == {"127.0.0.1": 0, "127.0.0.5": 2}, evicted
        finally:
            for _, s in sockets:
                s.close()
