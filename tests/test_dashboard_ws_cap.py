"""The dashboard's own port caps the WebSockets one client address holds open (issue 20's
last item; ``AFM_MAX_WEBSOCKETS_PER_ADDRESS``, :func:`frontend.viser_ext.capped_gate`),
repeated with raw handshakes on loopback against a real dashboard (no API needed: its login
state is set to "no tokens"). With a cap of 3: three handshakes from one address get 101,
the fourth 503 naming the cap, another address still gets 101; a handshake the gate refuses
(a foreign Origin) takes no slot; a slot comes back when the client closes, when the client
resets the connection, and when the server closes it (to a client that answers its close
frame).
"""

from __future__ import annotations

import socket
import struct
import time

import pytest

from frontend.testing import free_port
from tests.helpers import ws_handshake

CAP = 3


def _open(port: int, source: str, origin: str | None = None):
    return ws_handshake(port, source=source, origin=origin)


def _wait_open_count(dash, address: str, n: int) -> int:
    deadline = time.monotonic() + 10
    while dash.ws_cap.open_count(address) != n and time.monotonic() < deadline:
        time.sleep(0.02)
    return dash.ws_cap.open_count(address)


def _client(port: int, source: str):
    """A real WebSocket client (websockets' sync client: it answers a close frame) from
    ``source``."""
    import viser
    from websockets.sync.client import connect

    sock = socket.socket()
    sock.bind((source, 0))
    sock.settimeout(10)
    sock.connect(("127.0.0.1", port))
    url = f"http://127.0.0.1:{port}"
    return connect(
        url.replace("http://", "ws://"),
        sock=sock,
        origin=url,
        subprotocols=[f"viser-v{viser.__version__}"],
        open_timeout=10,
    )


def _peer_port(dash, client_id: int) -> int | None:
    conn = dash.server._websock_server._live_connections.get(client_id)
    return None if conn is None else conn.remote_address[1]


@pytest.fixture(scope="module")
def dash():
    from frontend.app import Dashboard

    d = Dashboard("http://127.0.0.1:9", port=free_port(), max_websockets_per_address=CAP)
    d._login_required = False
    try:
        yield d
    finally:
        d.stop()


def test_one_address_holds_the_cap_and_the_next_is_refused_with_503(dash):
    port, held = dash.port, []
    try:
        for _ in range(CAP):  # bounded: the cap
            s, answer = _open(port, "127.0.0.2")
            held.append(s)
            assert answer.startswith("HTTP/1.1 101"), answer
        s, answer = _open(port, "127.0.0.2")
        s.close()
        assert answer.startswith("HTTP/1.1 503 Service Unavailable"), answer
        assert f"too many WebSockets from this address ({CAP} open" in answer, answer
        assert "AFM_MAX_WEBSOCKETS_PER_ADDRESS" in answer, answer
        assert dash.ws_cap.open_count("127.0.0.2") == CAP  # the refused one took nothing
        s, answer = _open(port, "127.0.0.3")  # another address is not affected
        held.append(s)
        assert answer.startswith("HTTP/1.1 101"), answer
        # a handshake the gate refuses (foreign Origin) gets its 403, not the cap's 503
        s, answer = _open(port, "127.0.0.3", origin="http://evil.example")
        s.close()
        assert answer.startswith("HTTP/1.1 403"), answer
        assert _wait_open_count(dash, "127.0.0.3", 1) == 1
    finally:
        for s in held:
            s.close()
    assert _wait_open_count(dash, "127.0.0.2", 0) == 0
    assert _wait_open_count(dash, "127.0.0.3", 0) == 0


def test_a_slot_is_freed_however_the_socket_ends(dash):
    from frontend import viser_ext

    port, held = dash.port, []
    try:
        for _ in range(CAP):
            s, answer = _open(port, "127.0.0.4")
            held.append(s)
            assert answer.startswith("HTTP/1.1 101"), answer
        # 1. the client resets the connection (SO_LINGER 0: an RST, no close frame)
        rst = held.pop()
        rst.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        rst.close()
        assert _wait_open_count(dash, "127.0.0.4", CAP - 1) == CAP - 1
        s, answer = _open(port, "127.0.0.4")
        held.append(s)
        assert answer.startswith("HTTP/1.1 101"), answer
        # 2. the server closes one (as a logout does), to a client that answers the close
        #    frame (a raw socket that never answers holds it to websockets' close timeout)
        held.pop().close()
        assert _wait_open_count(dash, "127.0.0.4", CAP - 1) == CAP - 1
        with _client(port, "127.0.0.4") as ws:
            assert _wait_open_count(dash, "127.0.0.4", CAP) == CAP
            ours = [
                cid
                for cid in viser_ext.live_client_ids(dash.server)
                if _peer_port(dash, cid) == ws.local_address[1]
            ]
            assert len(ours) == 1, ours
            viser_ext.close_client(dash.server, ours[0])
            assert _wait_open_count(dash, "127.0.0.4", CAP - 1) == CAP - 1
        s, answer = _open(port, "127.0.0.4")
        held.append(s)
        assert answer.startswith("HTTP/1.1 101"), answer
        s, answer = _open(port, "127.0.0.4")  # full again
        s.close()
        assert answer.startswith("HTTP/1.1 503"), answer
    finally:
        for s in held:
            s.close()
    # 3. the client closes: every slot comes back
    assert _wait_open_count(dash, "127.0.0.4", 0) == 0


@pytest.mark.parametrize("bad", ["0", "100001", "abc", "1e3", "-3", "nan"])
def test_a_bad_cap_is_refused_naming_the_setting(monkeypatch, bad):
    from afmtune.commands.ui import _login_options

    monkeypatch.setenv("AFM_MAX_WEBSOCKETS_PER_ADDRESS", bad)
    with pytest.raises(ValueError, match=f"^AFM_MAX_WEBSOCKETS_PER_ADDRESS: .*{bad!r}"):
        _login_options()
    monkeypatch.setenv("AFM_MAX_WEBSOCKETS_PER_ADDRESS", "7")
    assert _login_options()["max_websockets_per_address"] == 7
