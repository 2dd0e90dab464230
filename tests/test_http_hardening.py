"""HTTP layer: the Host-header check (DNS rebinding) and the slow-client defences.

The fast tests use the ASGI app in-process; the slow one starts ``afmtune serve`` and opens
stalled sockets against it (the defences live in the server, not the app).
"""

from __future__ import annotations

import asyncio
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from starlette.testclient import WebSocketDenialResponse

from server.httpserver import BODY_IDLE_TIMEOUT_S, HEADER_TIMEOUT_S, connection_cap
from server.security import HostCheckMiddleware, allowed_host_names, host_name
from server.settings import ServerSettings
from server.testing import make_app

ROOT = Path(__file__).resolve().parents[1]
API = "/api/v1"
EVIL = "rebind.attacker.example:8000"


@pytest.fixture()
def client(tmp_path):
    with TestClient(make_app(tmp_path)) as c:  # no token: the loopback default
        yield c


# --- Host header ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "header, name",
    [
        ("localhost", "localhost"),
        ("LocalHost:8000", "localhost"),
        ("127.0.0.1:65535", "127.0.0.1"),
        ("[::1]", "::1"),
        ("[::1]:8000", "::1"),
        ("[0:0:0:0:0:0:0:1]:80", "::1"),  # the same address, spelled out
        ("::1", "::1"),  # bare IPv6 (malformed but unambiguous)
        ("rebind.attacker.example:8000", "rebind.attacker.example"),
        ("[not-an-ip]:80", None),
        ("host:port", None),
        ("a b", None),
        ("", None),
        ("example.com:123456", None),
    ],
)
def test_host_name_parses_port_and_brackets(header, name):
    assert host_name(header) == name


def test_dns_rebinding_request_is_refused_and_changes_nothing(client):
    r = client.post(f"{API}/scan/start", headers={"Host": EVIL, "Origin": f"http://{EVIL}"})
    assert r.status_code == 400
    assert "AFM_ALLOWED_HOSTS" in r.json()["detail"]
    assert "rebind.attacker.example" in r.json()["detail"]
    # GETs too (a rebinding page could read the API otherwise)
    assert client.get(f"{API}/scan", headers={"Host": EVIL}).status_code == 400
    assert client.get(f"{API}/scan", headers={"Host": "localhost"}).json()["state"] == "idle"


@pytest.mark.parametrize(
    "host", ["localhost", "localhost:8000", "127.0.0.1:1", "[::1]:8000", "[::1]", "testserver"]
)
def test_loopback_names_and_the_local_address_are_accepted(client, host):
    # "testserver" is the TestClient's local (server) address, like a container's own IP
    assert client.get(f"{API}/health", headers={"Host": host}).status_code == 200


def test_websocket_with_a_foreign_host_is_refused(client):
    with pytest.raises(WebSocketDenialResponse) as ei:
        with client.websocket_connect(f"{API}/stream", headers={"Host": EVIL}):
            pass
    assert ei.value.status_code == 400
    with client.websocket_connect(f"{API}/stream", headers={"Host": "127.0.0.1:8000"}) as ws:
        assert ws.receive_json()["type"] == "snapshot"


def test_configured_hosts_and_an_explicit_bind_address_are_accepted(tmp_path):
    app = make_app(tmp_path, allowed_hosts="Dashboard, 10.0.0.7,[FD00::1]")
    with TestClient(app) as c:
        for h in ("dashboard:8000", "10.0.0.7", "[fd00::1]:8000"):
            assert c.get(f"{API}/health", headers={"Host": h}).status_code == 200, h
        assert c.get(f"{API}/health", headers={"Host": "other:8000"}).status_code == 400
    tok = "t" * 20
    assert "192.168.1.5" in allowed_host_names(ServerSettings(host="192.168.1.5", api_token=tok))
    wild = allowed_host_names(ServerSettings(host="0.0.0.0", api_token=tok))
    assert wild == {"localhost", "127.0.0.1", "::1"}
    assert allowed_host_names(ServerSettings(host="::", api_token=tok)) == wild


@pytest.mark.parametrize("bad", ["*", "*.example.com", "example.com:80", "a b", "http://x"])
def test_allowed_hosts_setting_refuses_wildcards_ports_and_junk(bad):
    with pytest.raises(ValidationError, match="allowed_hosts"):
        ServerSettings(allowed_hosts=bad)


def _asgi_status(headers: list[tuple[bytes, bytes]]) -> tuple[int, bytes]:
    sent = []

    async def app(scope, receive, send):  # pragma: no cover - must not be reached
        raise AssertionError("passed")

    async def send(m):
        sent.append(m)

    async def receive():
        return {"type": "http.request", "body": b""}

    scope = {"type": "http", "method": "GET", "path": "/", "headers": headers, "server": None}
    asyncio.run(HostCheckMiddleware(app, {"localhost"})(scope, receive, send))
    return sent[0]["status"], sent[1]["body"]


def test_missing_or_duplicate_host_header_is_refused():
    assert _asgi_status([]) == (400, b'{"detail": "missing Host header"}')
    status, body = _asgi_status([(b"host", b"localhost"), (b"host", b"evil.example")])
    assert status == 400 and b"exactly one Host" in body


def test_connection_cap_leaves_fds_for_the_server():
    assert connection_cap(1024) == 1024 - 256
    assert connection_cap(1 << 20) == 4096
    assert connection_cap(100) == 32


def test_raise_fd_limit_lifts_the_soft_limit_to_the_hard_one():
    code = (
        "import resource; from server.httpserver import raise_fd_limit;"
        "h = resource.getrlimit(resource.RLIMIT_NOFILE)[1];"
        "resource.setrlimit(resource.RLIMIT_NOFILE, (256, h));"
        "print(raise_fd_limit() == (h, h), resource.getrlimit(resource.RLIMIT_NOFILE)[0] == h)"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.split() == ["True", "True"], out.stderr


# --- the guard on a real uvicorn, with small limits (fast) --------------------------------------


async def _tiny_app(scope, receive, send):
    if scope["type"] != "http":
        return
    while (await receive()).get("more_body"):
        pass
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


@pytest.fixture()
def tiny_server():
    """uvicorn in a thread with the guard at 1 s head / 1 s body timeouts and 20 connections."""
    import threading

    import uvicorn

    from server.httpserver import uvicorn_options

    opts = uvicorn_options(20)
    opts["http"] = type(
        "Fast", (opts["http"],), {"header_timeout_s": 1.0, "body_idle_timeout_s": 1.0}
    )
    port = _free_port()
    config = uvicorn.Config(_tiny_app, port=port, log_level="error", lifespan="off", **opts)
    server = uvicorn.Server(config)
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    for _ in range(100):
        if server.started:
            break
        time.sleep(0.05)
    yield port, server
    server.should_exit = True
    t.join(10)


def _read_until_closed(s: socket.socket, timeout_s: float) -> tuple[bytes, float]:
    t0 = time.monotonic()
    s.settimeout(timeout_s)
    data = b""
    while True:
        try:
            chunk = s.recv(4096)
        except ConnectionResetError:  # closed with our unread bytes in its buffer
            chunk = b""
        if not chunk:
            return data, time.monotonic() - t0
        data += chunk


def _get(port: int) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=5) as c:
        c.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        return _read_until_closed(c, 5)[0]


def test_guard_head_deadline_is_total_not_idle(tiny_server):
    port, _ = tiny_server
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    t0 = time.monotonic()
    s.sendall(b"GET / HTTP/1.1\r\n")
    for _ in range(4):  # a byte every 0.4 s would keep an idle timer from ever firing
        time.sleep(0.4)
        try:
            s.sendall(b"X")
        except OSError:
            break
    data, _ = _read_until_closed(s, 5)
    assert data.startswith(b"HTTP/1.1 408 ")
    assert 0.9 <= time.monotonic() - t0 < 3.0
    s.close()


def _served_then_stalled(port: int, served: tuple[bytes, ...], stalled: bytes) -> None:
    """On one connection: ``served`` (its parts 0.6 s apart, within the 1 s idle timeout)
    is answered 200, then ``stalled`` (never finished) gets a 408 well before 3 s."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(served[0])
    for chunk in served[1:]:  # progress within the idle timeout is fine
        time.sleep(0.6)
        s.sendall(chunk)
    assert s.recv(4096).startswith(b"HTTP/1.1 200 ")
    s.sendall(stalled)
    data, dt = _read_until_closed(s, 5)
    assert data.startswith(b"HTTP/1.1 408 ") and dt < 3.0
    s.close()


def test_guard_keep_alive_request_gets_its_own_head_deadline(tiny_server):
    get = b"GET / HTTP/1.1\r\nHost: x\r\n"
    _served_then_stalled(tiny_server[0], (get + b"\r\n",), get + b"X-Half: ")


def test_guard_body_idle_timeout_and_progress(tiny_server):
    post = b"POST / HTTP/1.1\r\nHost: x\r\nContent-Length: 6\r\n\r\nab"
    _served_then_stalled(tiny_server[0], (post, b"cd", b"ef"), post)


def test_guard_head_size_limit(tiny_server):
    port, _ = tiny_server
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    t0 = time.monotonic()
    # 67 KiB of header lines in one go, never finished
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n" + 33 * (b"X-Pad: " + b"a" * 2040 + b"\r\n"))
    data, _ = _read_until_closed(s, 5)
    assert time.monotonic() - t0 < 0.9  # closed before the 1 s head deadline
    assert data.startswith(b"HTTP/1.1 431 ") or data == b""  # b"": reset, reply lost
    s.close()


def test_guard_cap_evicts_the_longest_waiting_connection(tiny_server):
    port, server = tiny_server
    stalled = []
    for _ in range(50):
        c = socket.create_connection(("127.0.0.1", port), timeout=5)
        c.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nX-Slow: ")
        stalled.append(c)
    time.sleep(0.2)
    assert len(server.server_state.connections) <= 20
    assert _get(port).startswith(b"HTTP/1.1 200 ")  # a prompt request still gets in
    # the oldest were the ones closed, with a 503
    first, _ = _read_until_closed(stalled[0], 5)
    assert first.startswith(b"HTTP/1.1 503 ")
    for c in stalled:
        c.close()


# --- a real server under stalled clients -------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _health_s(port: int) -> float:
    """Seconds for one GET /health on a fresh connection (fails on anything but 200)."""
    t = time.monotonic()
    r = httpx.get(f"http://127.0.0.1:{port}{API}/health", timeout=10.0)
    assert r.status_code == 200
    return time.monotonic() - t


@pytest.mark.slow
def test_stalled_clients_are_dropped_and_health_still_answers(tmp_path):
    from tests.helpers import start_serve_forked

    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("AFM_API_TOKEN", None)
    # forked from this process's fork server (the imports done once); a plain subprocess
    # when the environment differs; /health answered 200 before it returns
    p, url = start_serve_forked(tmp_path, env, 60.0)
    port = int(url.split(":")[2].split("/")[0])
    socks: list[socket.socket] = []
    try:
        _health_s(port)

        # the DNS-rebinding reproduction of the issue
        r = httpx.post(
            f"http://127.0.0.1:{port}{API}/scan/start",
            headers={"Host": f"rebind.attacker.example:{port}", "Origin": f"http://{EVIL}"},
        )
        assert r.status_code == 400
        assert httpx.get(f"http://127.0.0.1:{port}{API}/scan").json()["state"] == "idle"

        t0 = time.monotonic()
        for i in range(240):  # below the per-address cap (256): all from 127.0.0.1
            s = socket.create_connection(("127.0.0.1", port), timeout=5)
            if i % 3:  # 160 with half a request head
                s.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            else:  # 80 with a full head and a stalled body
                s.sendall(
                    b"POST /api/v1/designs HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                    b'Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{"na'
                )
            socks.append(s)
        latencies = [_health_s(port) for _ in range(3)]
        assert max(latencies) < 2.0, latencies

        # the server closes every stalled socket (EOF), after its 408 reply
        pending = {s: b"" for s in socks}
        closed_after = []
        while pending and time.monotonic() - t0 < 45.0:
            ready, _, _ = select.select(list(pending), [], [], 1.0)
            for s in ready:
                try:
                    data = s.recv(4096)
                except ConnectionError:
                    data = b""
                if data:
                    pending[s] += data
                else:
                    assert pending.pop(s).startswith(b"HTTP/1.1 408 "), "reply before close"
                    closed_after.append(time.monotonic() - t0)
        assert not pending, f"{len(pending)} of 240 stalled sockets still open after 45 s"
        # no earlier than the timeouts, and not much later
        assert min(closed_after) >= HEADER_TIMEOUT_S - 1.0
        assert max(closed_after) <= BODY_IDLE_TIMEOUT_S + 15.0
        print(
            f"/health under 240 stalled sockets: max {max(latencies) * 1e3:.0f} ms; "
            f"all closed by the server within {max(closed_after):.1f} s"
        )
        assert _health_s(port) < 2.0
    finally:
        for s in socks:
            s.close()
        p.terminate()
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_the_installed_uvicorn_has_what_the_guard_overrides():
    """The guard subclasses uvicorn's internal httptools protocol: every method it hooks
    must exist there, and the server state its registry is kept beside must be weakly
    referable. Fails (here, and at start-up) when uvicorn's internals change."""
    import weakref

    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    from uvicorn.server import ServerState

    from server.httpserver import _HOOKS, uvicorn_options

    assert [h for h in _HOOKS if not callable(getattr(HttpToolsProtocol, h, None))] == []
    weakref.WeakKeyDictionary()[ServerState()] = {}
    assert issubclass(uvicorn_options(10)["http"], HttpToolsProtocol)
