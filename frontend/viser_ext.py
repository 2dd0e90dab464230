"""What the dashboard needs from viser beyond its public API, in one place.

viser 1.1 sets a slider's marks only when the slider is made (``add_slider(marks=...)``);
changing them later means assigning the private ``_marks`` prop, which viser then syncs to
every browser like any prop. A GUI callback can only be fired by a browser; the tests fire
one as a browser would (:func:`fire_as_client`) through the handle's private callback
list. :class:`MessageLog` records what the server queues for its browsers (tests and
profiling) by wrapping its websocket's ``queue_message``. All are checked against the
installed viser by ``tests/test_frontend_viser_ext.py``, which fails when these internals
change.

The login (:mod:`frontend.login`) needs three more: :func:`gated_server` puts a gate in
front of the page and the WebSocket (viser hands its file server to ``websockets``'
``serve(process_request=...)``; the gate wraps it), :func:`connection_headers` reads the
handshake headers (the session cookie) of a connected browser, and
:func:`run_callbacks_as` runs each GUI callback with the acting user of the browser that
fired it set (viser submits callbacks with their ``GuiEvent`` to its thread pool).

The dashboard's port caps the WebSockets one client address holds open, as the API's
stream does (:mod:`server.ws_cap`, ``AFM_MAX_WEBSOCKETS_PER_ADDRESS``): ``gated_server``'s
``ws_cap`` counts each accepted handshake against its client's address (the peer, or a
trusted proxy's ``X-Forwarded-For``: ``client_address``), refuses one more with HTTP 503
naming the cap, before the gate runs, and gives the slot back when the connection ends —
a close from either side, a reset, a handshake that fails after the gate — since it waits
on the connection's own end (``websockets``' ``wait_closed``, which the lost transport
resolves).
"""

from __future__ import annotations

import asyncio
import contextlib
import contextvars
import http
import threading
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from viser import GuiEvent
from viser._messages import GuiSliderMark, GuiUpdateMessage

__all__ = [
    "MessageLog",
    "capped_gate",
    "approx_bytes",
    "close_client",
    "connection_headers",
    "fire_as_client",
    "gated_server",
    "live_client_ids",
    "peer_address",
    "run_callbacks_as",
    "set_slider_marks",
    "slider_marks",
]


def set_slider_marks(slider, marks: Iterable[tuple[float, str]]) -> None:
    """Show ``marks`` — ``(value, label)`` pairs — under ``slider`` (in every browser)."""
    slider._marks = tuple(GuiSliderMark(value=float(v), label=str(lab)) for v, lab in marks)


def slider_marks(slider) -> tuple[tuple[float, str], ...]:
    """The ``(value, label)`` marks ``slider`` shows."""
    return tuple((m.value, m.label) for m in (slider._marks or ()))


def fire_as_client(handle, value: Any, client: Any, client_id: int = 1) -> None:
    """Set ``handle.value`` without callbacks, then run its update callbacks as if the
    browser ``client`` (any non-None object) had moved it — what viser does when a
    browser sends an update. For tests and benchmarks."""
    impl = handle._impl
    impl.value = type(impl.value)(value)
    for cb in list(impl.update_cb):
        cb(GuiEvent(client=client, client_id=client_id, target=handle))


def approx_bytes(v) -> int:
    """Payload size of a message's fields: array and byte sizes, string lengths."""
    if isinstance(v, np.ndarray | np.generic):
        return int(v.nbytes)
    if isinstance(v, bytes | str):
        return len(v)
    if isinstance(v, dict):
        return sum(approx_bytes(x) + len(str(k)) for k, x in v.items())
    if isinstance(v, list | tuple):
        return sum(approx_bytes(x) for x in v) + 1
    return 8


class MessageLog:
    """Every message a viser server queues for its browsers while :attr:`on`: a list of
    ``(type name, uuid or scene node name, sorted update keys, approx. bytes)``.

    It wraps the server's ``queue_message`` (an in-process dashboard: tests, profiling);
    :meth:`close` unwraps it."""

    def __init__(self, server) -> None:
        self._ws = server._websock_server
        self._orig = self._ws.queue_message
        self.on = False
        self.entries: list[tuple[str, str, tuple[str, ...], int]] = []
        self._ws.queue_message = self._record

    def _record(self, msg) -> None:
        if self.on:
            if isinstance(msg, GuiUpdateMessage):
                key, keys, nb = msg.uuid, tuple(sorted(msg.updates)), approx_bytes(msg.updates)
            else:  # a scene or other message: its fields (scene nodes have a name)
                fields = vars(msg)
                key, keys, nb = str(fields.get("name", "")), (), approx_bytes(fields)
            self.entries.append((type(msg).__name__, key, keys, nb))
        self._orig(msg)

    def updates_of(self, *handles) -> list:
        """The GUI updates of these handles recorded so far."""
        uuids = {h._impl.uuid for h in handles}
        return [e for e in self.entries if e[0] == "GuiUpdateMessage" and e[1] in uuids]

    def close(self) -> None:
        self._ws.queue_message = self._orig


# --- the login's hooks ------------------------------------------------------------------------

_gate_lock = threading.Lock()
_next_gate: Callable | None = None


def _install_serve_hook() -> None:
    """Wrap ``websockets.asyncio.server.serve`` (which viser's server thread calls) once:
    a server started inside :func:`gated_server` gets that gate before its own
    ``process_request``; every other server is untouched."""
    import websockets.asyncio.server as wss

    if getattr(wss.serve, "_afmtune_gated", False):
        return
    original = wss.serve

    def serve(handler, *args, process_request=None, **kwargs):
        gate = _next_gate
        if gate is not None:
            inner = process_request

            async def process_request(connection, request):  # noqa: F811 - the gated one
                return await gate(connection, request, inner)

        return original(handler, *args, process_request=process_request, **kwargs)

    serve._afmtune_gated = True
    wss.serve = serve


def _is_websocket(request) -> bool:
    return request.headers.get("Upgrade", "").lower() == "websocket"


def _refusal(status: int, reason: str):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    body = reason.encode("utf-8")
    headers = Headers(
        {
            "Content-Type": "text/plain; charset=utf-8",
            "Content-Length": str(len(body)),
            "Cache-Control": "no-store",
            "Retry-After": "5",
        }
    )
    return Response(status, http.HTTPStatus(status).phrase, headers, body)


def capped_gate(gate: Callable, ws_cap, client_address: Callable) -> Callable:
    """``gate`` with the per-address WebSocket cap in front (module docstring).

    ``ws_cap``: a :class:`server.ws_cap.WebSocketCap`; ``client_address(connection,
    request)``: the address a handshake counts against. A handshake the gate refuses (it
    returns a response) gives its slot back at once; one it lets through keeps it until
    the connection is closed, however that happens."""
    pending: set = set()  # the release tasks (a task nobody references may be collected)

    async def release_when_closed(connection, address: str) -> None:
        try:
            await connection.wait_closed()
        finally:
            ws_cap.release(address)

    async def check(connection, request, inner):
        if not _is_websocket(request):
            return await gate(connection, request, inner)
        address = client_address(connection, request)
        if not ws_cap.acquire(address):
            return _refusal(503, "dashboard: " + ws_cap.refusal(address))
        try:
            response = await gate(connection, request, inner)
        except BaseException:
            ws_cap.release(address)
            raise
        if response is not None:  # refused (or answered) by the gate: not a WebSocket
            ws_cap.release(address)
            return response
        task = asyncio.get_running_loop().create_task(release_when_closed(connection, address))
        pending.add(task)
        task.add_done_callback(pending.discard)
        return None

    return check


@contextlib.contextmanager
def gated_server(gate: Callable, *, ws_cap=None, client_address: Callable | None = None):
    """Make the ``viser.ViserServer`` created inside this block call
    ``await gate(connection, request, inner)`` for every HTTP request and WebSocket
    handshake, where ``inner`` is viser's own file server (``inner(connection, request)``).
    (``ViserServer()`` returns only once its server listens, so the gate is in place
    before the first request.) With ``ws_cap`` (a :class:`server.ws_cap.WebSocketCap`),
    the WebSockets of one ``client_address(connection, request)`` (default: the peer's)
    are capped in front of the gate (:func:`capped_gate`)."""
    global _next_gate
    if ws_cap is not None:
        gate = capped_gate(gate, ws_cap, client_address or peer_address)
    with _gate_lock:
        _install_serve_hook()
        _next_gate = gate
        try:
            yield
        finally:
            _next_gate = None


def peer_address(connection, request=None) -> str:
    """The TCP peer's address of a ``websockets`` connection ("" when unknown)."""
    remote = connection.remote_address
    return str(remote[0]) if remote else ""


def connection_headers(server, client_id: int):
    """The WebSocket handshake headers of the connected browser ``client_id`` (None when
    it is gone)."""
    conn = server._websock_server._live_connections.get(client_id)
    request = getattr(conn, "request", None)
    return None if request is None else request.headers


def live_client_ids(server) -> list[int]:
    """The ids of every open browser connection (also those viser has not yet made a
    client handle for)."""
    return list(server._websock_server._live_connections)


def close_client(server, client_id: int) -> None:
    """Close the WebSocket of browser ``client_id`` (from any thread)."""
    ws = server._websock_server
    conn, loop = ws._live_connections.get(client_id), ws._background_event_loop
    if conn is not None and loop is not None:
        asyncio.run_coroutine_threadsafe(conn.close(1008, "logged out"), loop)


def run_callbacks_as(server, var: contextvars.ContextVar, value_for: Callable[[int], Any]) -> None:
    """Run every GUI callback of ``server`` with ``var`` set to ``value_for(client_id)`` of
    the browser that fired it (None for a value the server set). Viser submits a
    callback as ``executor.submit(cb, event)``; the executor's ``submit`` is wrapped."""
    executor = server._thread_executor
    submit = executor.submit

    def submit_as_client(fn, /, *args, **kwargs):
        event = args[0] if args else None
        cid = getattr(event, "client_id", None) if hasattr(event, "client") else None
        ctx = contextvars.copy_context()
        ctx.run(var.set, value_for(cid) if cid is not None and event.client is not None else None)
        return submit(ctx.run, fn, *args, **kwargs)

    executor.submit = submit_as_client
