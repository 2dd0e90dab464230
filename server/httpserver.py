"""The HTTP server side of ``afmtune serve``: uvicorn, plus the slow-client defences it lacks.

uvicorn (checked in its 0.57 source, ``protocols/http/httptools_impl.py``) arms a timer only
*after* a response, for keep-alive (``timeout_keep_alive``). A client that connects and sends
nothing, half a request head, or a head and then part of a body, is kept open for ever: there
is no header-read or body-read timeout. ``h11_max_incomplete_event_size`` applies to the h11
parser only (uvicorn uses httptools when it is installed, which has no limit on the size of a
request head), and ``limit_concurrency`` counts *every* open connection, stalled ones
included, and answers 503 to new requests once reached — so under a slow-client flood it
would refuse ``/health`` too rather than protect it.

:class:`GuardedHttpToolsProtocol` is uvicorn's own httptools protocol (passed through
uvicorn's ``http=`` setting) with:

* a header deadline: the whole request head must arrive within :data:`HEADER_TIMEOUT_S` of the
  connection being opened (or of the first byte of a keep-alive request); a client that
  trickles a byte now and then is dropped all the same. The reply is ``408`` and a close;
* a head size limit (:data:`MAX_HEAD_BYTES`, ``431``);
* a body idle timeout: while the application is waiting for request body, each chunk must
  arrive within :data:`BODY_IDLE_TIMEOUT_S` of the last (``408`` and close). Time in which the
  server itself has paused reading, or has not yet asked for the body of an
  ``Expect: 100-continue`` request, does not count;
* a send timeout: when the client stops reading a response (the transport's write buffer is
  above its high-water mark and uvicorn has paused writing), it must start reading again
  within :data:`SEND_TIMEOUT_S`, or the connection is aborted — its unsent bytes dropped, so
  a reader that never reads frees its memory (the reset drops the kernel's copy too). uvicorn
  itself waits for ever (its ``send`` awaits ``drain``; even its keep-alive ``close()``
  waits for the buffer to empty). The kernel's send buffer is fixed at
  :data:`SEND_BUFFER_BYTES` so that a stall shows up here instead of vanishing into an
  auto-tuned kernel buffer of megabytes;
* a connection cap: when a new connection would exceed ``max_connections``, the connection
  that has waited longest on its client (head or body not complete, idle keep-alive, or a
  response it does not read) is closed to make room, so a flood of stalled sockets or slow
  readers cannot keep a prompt request such as ``/health`` out. If no connection is waiting
  on its client, the new one is closed;
* a stalled-writer cap: at most ``max_stalled_writers`` (:data:`MAX_STALLED_WRITERS`)
  connections may have a response their client does not read; beyond it the longest-stalled
  is aborted, so their buffers stay bounded (thousands of full kernel buffers push loopback
  TCP into memory pressure, and then every connection crawls);
* a per-address cap: one client address holds at most ``max_connections_per_address``
  connections (:data:`MAX_CONNECTIONS_PER_ADDRESS`); beyond it, that address's own
  longest-waiting connection makes room, or, when none of its connections waits on it, the
  new one is refused (``503``). One machine cannot fill the server's cap. A trusted reverse
  proxy (``AFM_TRUSTED_PROXIES``) is exempt: every client behind it shares its address, and
  it bounds them per client itself (``deploy/nginx.conf.template``, compose's front);
  without the exemption the cap resets the proxy's connections, a ``/health`` probe's among
  them. An upgraded
  connection (a WebSocket) leaves this count; the stream caps those per address itself
  (:mod:`server.ws_cap`, 32).

:func:`raise_fd_limit` raises the soft limit on open files to the hard limit, and
:func:`connection_cap` sizes the cap below it, so that accepting never fails for want of fds.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import socket
import struct
import time
import weakref

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = [
    "BODY_IDLE_TIMEOUT_S",
    "FD_RESERVE",
    "GuardedHttpToolsProtocol",
    "HEADER_TIMEOUT_S",
    "KEEP_ALIVE_TIMEOUT_S",
    "MAX_CONNECTIONS",
    "MAX_CONNECTIONS_PER_ADDRESS",
    "MAX_STALLED_WRITERS",
    "SEND_BUFFER_BYTES",
    "SEND_TIMEOUT_S",
    "MAX_HEAD_BYTES",
    "connection_cap",
    "raise_fd_limit",
    "uvicorn_options",
]

log = logging.getLogger("afmtune.server.http")

#: the request head (request line and headers) must be complete this long after it started
HEADER_TIMEOUT_S = 10.0
#: while the application waits for body, the next chunk must come within this
BODY_IDLE_TIMEOUT_S = 15.0
#: uvicorn's own timer for an idle keep-alive connection between requests
KEEP_ALIVE_TIMEOUT_S = 5
#: largest request head accepted (bytes); the API's heads are a few hundred bytes
MAX_HEAD_BYTES = 64 * 1024
#: a response the client stopped reading must be read again within this (else: aborted)
SEND_TIMEOUT_S = 10.0
#: the kernel's send buffer per connection (Linux doubles it): without a fixed size, loopback
#: and LAN sockets auto-tune up to 4 MiB, take a whole docs bundle for a client that never
#: reads, and the server's send timeout never sees the stall
SEND_BUFFER_BYTES = 64 * 1024
#: connections whose client does not read their response, at most (server-wide): beyond it
#: the longest-stalled is aborted. Each holds a kernel send buffer (2 × SEND_BUFFER_BYTES)
#: and uvicorn's write buffer; thousands of them push loopback TCP into memory pressure,
#: which slows every connection, /health's too
MAX_STALLED_WRITERS = 512
#: upper bound of the connection cap, whatever the fd limit
MAX_CONNECTIONS = 4096
#: connections one client address may hold (a browser opens ~6, the dashboard a pool of ~20)
MAX_CONNECTIONS_PER_ADDRESS = 256
#: file descriptors kept free for the database, the scanner link, logs and the dashboard
FD_RESERVE = 256


#: SO_LINGER on, 0 s: close() resets the connection and drops the unsent bytes
_LINGER_RESET = struct.pack("ii", 1, 0)


def raise_fd_limit() -> tuple[int, int]:
    """Raise the soft ``RLIMIT_NOFILE`` to the hard limit (where possible); (soft, hard) after."""
    try:
        import resource
    except ImportError:  # not POSIX
        return (MAX_CONNECTIONS + FD_RESERVE, MAX_CONNECTIONS + FD_RESERVE)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 20)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as exc:
            log.warning("could not raise the open-file limit from %d to %d: %s", soft, target, exc)
    return soft, hard


def connection_cap(fd_soft_limit: int) -> int:
    """Connections allowed at once: :data:`MAX_CONNECTIONS`, less if the fd limit is low."""
    return max(32, min(MAX_CONNECTIONS, fd_soft_limit - FD_RESERVE))


def _simple_response(status: bytes, msg: str) -> bytes:
    body = msg.encode("ascii")
    return (
        b"HTTP/1.1 " + status + b"\r\ncontent-type: text/plain; charset=utf-8\r\n"
        b"content-length: " + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n" + body
    )


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with header/body/send timeouts and connection caps."""

    header_timeout_s: float = HEADER_TIMEOUT_S
    body_idle_timeout_s: float = BODY_IDLE_TIMEOUT_S
    send_timeout_s: float = SEND_TIMEOUT_S
    send_buffer_bytes: int = SEND_BUFFER_BYTES
    max_head_bytes: int = MAX_HEAD_BYTES
    max_connections: int = MAX_CONNECTIONS
    max_connections_per_address: int = MAX_CONNECTIONS_PER_ADDRESS
    max_stalled_writers: int = MAX_STALLED_WRITERS
    #: client networks the per-address cap does not apply to (trusted reverse proxies)
    uncapped_networks: tuple = ()

    # per-connection guard state, set up in connection_made
    _guard_timer = None
    _guard_state: str | None = None  # "head", "body" or None
    _head_bytes = 0
    _send_timer = None  # armed while the client does not read our response
    _address: str | None = None  # the client's address, as counted by the per-address cap

    # -- the registries of this server's connections ---------------------------------------
    def _waiting(self) -> dict:
        """The connections of this server waiting on their client, oldest first (kept
        beside uvicorn's ``ServerState``, which is shared by a server's connections)."""
        return _WAITING.setdefault(self.server_state, {})

    def _peers(self) -> dict:
        """This server's HTTP connections by client address: {address: {protocol: None}}."""
        return _BY_ADDRESS.setdefault(self.server_state, {})

    def _mark_waiting(self) -> None:
        reg = self._waiting()
        reg.pop(self, None)
        reg[self] = time.monotonic()

    def _unmark_waiting(self) -> None:
        if self._send_timer is None:  # a client not reading our response is still waited on
            self._waiting().pop(self, None)

    def _forget_address(self) -> None:
        if self._address is None:
            return
        peers = self._peers()
        mine = peers.get(self._address)
        if mine is not None:
            mine.pop(self, None)
            if not mine:
                del peers[self._address]
        self._address = None

    # -- timers ---------------------------------------------------------------------------------
    def _cancel_guard(self) -> None:
        if self._guard_timer is not None:
            self._guard_timer.cancel()
            self._guard_timer = None
        self._guard_state = None

    def _stalled(self) -> dict:
        """This server's connections whose client does not read, longest-stalled first."""
        return _STALLED.setdefault(self.server_state, {})

    def _cancel_send_timer(self) -> None:
        if self._send_timer is not None:
            self._send_timer.cancel()
            self._send_timer = None
            self._stalled().pop(self, None)

    def _arm(self, state: str, delay: float) -> None:
        if self._guard_timer is not None:
            self._guard_timer.cancel()
        self._guard_state = state
        self._guard_timer = self.loop.call_later(delay, self._on_guard_timeout)

    def _abort(self) -> None:
        """Drop the connection now with a reset, unsent bytes and all: ``close()`` would
        wait for a client that does not read, and a plain close of the socket would leave
        its bytes to the kernel (an orphan socket that sends them for minutes)."""
        self._cancel_guard()
        self._cancel_send_timer()
        self._unmark_waiting()
        if self.transport is None:
            return
        sock = self.transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError, AttributeError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _LINGER_RESET)
        self.transport.abort()

    def _refuse(self, status: bytes, msg: str) -> None:
        """Answer ``status`` (unless a response is under way) and close the connection."""
        if self._send_timer is not None:  # it does not read: nothing more can reach it
            self._abort()
            return
        self._cancel_guard()
        self._unmark_waiting()
        if self.transport is None or self.transport.is_closing():
            return
        cycle = self.cycle
        if cycle is None or cycle.response_complete or not cycle.response_started:
            self.transport.write(_simple_response(status, msg))
        if cycle is not None and not cycle.response_complete:
            cycle.disconnected = True  # the application sees http.disconnect, sends nothing
            cycle.message_event.set()
        self.transport.close()

    def _on_guard_timeout(self) -> None:
        self._guard_timer = None
        if self._guard_state == "head":
            log.debug("%s: request head not complete in %.0f s", self.client, self.header_timeout_s)
            self._refuse(b"408 Request Timeout", "request head not received in time")
        elif self._guard_state == "body":
            cycle = self.cycle
            if cycle is None or not cycle.more_body:
                self._guard_state = None
                return
            waiting_on_server = self.flow.read_paused or cycle.waiting_for_100_continue
            if waiting_on_server and not cycle.response_complete:
                # the server is not reading (back-pressure, or the app has not asked yet)
                self._arm("body", self.body_idle_timeout_s)
                return
            log.debug("%s: request body stalled for %.0f s", self.client, self.body_idle_timeout_s)
            self._refuse(b"408 Request Timeout", "request body not received in time")

    def _on_send_timeout(self) -> None:
        self._send_timer = None
        log.debug("%s: response not read for %.0f s: aborted", self.client, self.send_timeout_s)
        self._abort()

    # -- uvicorn protocol hooks -----------------------------------------------------------------
    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        sock = transport.get_extra_info("socket")
        if sock is not None:
            with contextlib.suppress(OSError, AttributeError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
        self._head_bytes = 0
        self._arm("head", self.header_timeout_s)
        self._mark_waiting()
        address = self.client[0] if self.client else ""
        if not _in_networks(address, self.uncapped_networks):
            self._address = address
            mine = self._peers().setdefault(address, {})
            mine[self] = None
            if len(mine) > self.max_connections_per_address:
                self._make_room_for_address(mine)
        if not transport.is_closing() and len(self.connections) > self.max_connections:
            self._make_room()

    def _make_room_for_address(self, mine: dict) -> None:
        """This address is over its cap: close its longest-waiting connection, or this one."""
        waiting = self._waiting()
        victim = min(
            (p for p in mine if p is not self and p in waiting),
            key=waiting.__getitem__,
            default=self,
        )
        log.debug(
            "per-address cap %d reached by %s: closing %s",
            self.max_connections_per_address,
            self._address,
            victim.client,
        )
        victim._refuse(b"503 Service Unavailable", "too many connections from this address")
        if victim is self:
            self._forget_address()

    def _make_room(self) -> None:
        reg = self._waiting()
        for victim in list(reg):
            if victim is self:
                continue
            log.debug("connection cap %d reached: closing %s", self.max_connections, victim.client)
            victim._refuse(b"503 Service Unavailable", "too many connections")
            return
        self._refuse(b"503 Service Unavailable", "too many connections")

    def connection_lost(self, exc) -> None:
        self._cancel_guard()
        self._cancel_send_timer()
        self._unmark_waiting()
        self._forget_address()
        super().connection_lost(exc)

    def pause_writing(self) -> None:
        super().pause_writing()
        if self._send_timer is None:
            self._send_timer = self.loop.call_later(self.send_timeout_s, self._on_send_timeout)
            self._mark_waiting()  # evictable: it is the client that holds this up
            stalled = self._stalled()
            stalled[self] = None
            if len(stalled) > self.max_stalled_writers:
                oldest = next(iter(stalled))
                log.debug("%d stalled writers: aborting %s", len(stalled), oldest.client)
                oldest._abort()

    def resume_writing(self) -> None:
        super().resume_writing()
        if self._send_timer is not None:
            self._cancel_send_timer()
            idle = self.cycle is None or (self.cycle.response_complete and not self.pipeline)
            if self._guard_state is None and not idle:
                self._unmark_waiting()

    def data_received(self, data: bytes) -> None:
        if self._guard_state == "head":
            self._head_bytes += len(data)
        super().data_received(data)
        if self._guard_state == "head" and self._head_bytes > self.max_head_bytes:
            self._refuse(b"431 Request Header Fields Too Large", "request head too large")

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._guard_state != "head":  # a keep-alive request: its own head deadline
            self._head_bytes = 0
            self._arm("head", self.header_timeout_s)
            self._mark_waiting()

    def on_headers_complete(self) -> None:
        self._cancel_guard()
        self._unmark_waiting()
        super().on_headers_complete()

    def _start_asgi_task(self, cycle, app) -> None:
        super()._start_asgi_task(cycle, app)
        if cycle.more_body and not cycle.response_complete:
            self._arm("body", self.body_idle_timeout_s)
            self._mark_waiting()

    def on_body(self, body: bytes) -> None:
        super().on_body(body)
        if self._guard_state == "body":
            self._arm("body", self.body_idle_timeout_s)

    def on_message_complete(self) -> None:
        super().on_message_complete()
        if self._guard_state == "body":
            self._cancel_guard()
            self._unmark_waiting()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self._guard_state is None and not self.pipeline:
            self._mark_waiting()  # idle keep-alive: uvicorn's own timer closes it

    def handle_websocket_upgrade(self) -> None:
        self._cancel_guard()
        self._cancel_send_timer()
        self._unmark_waiting()
        self._forget_address()  # a WebSocket has its own cap per address (server.ws_cap)
        super().handle_websocket_upgrade()


#: the uvicorn (HttpToolsProtocol) methods the guard hooks into; checked at start
#: per uvicorn ServerState (one per server): its connections waiting on their client
_WAITING: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: per uvicorn ServerState: its connections whose client does not read (oldest first)
_STALLED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
#: per uvicorn ServerState: its HTTP connections by client address
_BY_ADDRESS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()

_HOOKS = (
    "connection_made",
    "connection_lost",
    "data_received",
    "on_message_begin",
    "on_headers_complete",
    "_start_asgi_task",
    "on_body",
    "on_message_complete",
    "on_response_complete",
    "handle_websocket_upgrade",
    "pause_writing",
    "resume_writing",
)


def _in_networks(address: str, networks: tuple) -> bool:
    """True when ``address`` (an IP literal) is in one of ``networks``."""
    if not networks:
        return False
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return False
    return any(ip in net for net in networks)


def uvicorn_options(
    max_connections: int,
    max_connections_per_address: int = MAX_CONNECTIONS_PER_ADDRESS,
    trusted_proxies=(),
) -> dict:
    """The uvicorn.Config keyword arguments for the HTTP layer (``max_connections`` in all,
    ``max_connections_per_address`` from one client address, except from
    ``trusted_proxies``: AFM_TRUSTED_PROXIES' addresses or networks, which also are the only
    peers whose X-Forwarded-For and X-Forwarded-Proto uvicorn believes).

    Raises RuntimeError if the installed uvicorn lacks a method the guard relies on (its
    httptools protocol is an internal class), rather than serving without the timeouts.
    """
    missing = [h for h in _HOOKS if not callable(getattr(HttpToolsProtocol, h, None))]
    if missing:
        import uvicorn

        raise RuntimeError(
            f"uvicorn {uvicorn.__version__}: HttpToolsProtocol lacks {', '.join(missing)}; "
            "the slow-client guard (server/httpserver.py) needs updating"
        )
    protocol = type(
        "GuardedHttpToolsProtocol",
        (GuardedHttpToolsProtocol,),
        {
            "max_connections": max_connections,
            "max_connections_per_address": max(
                1, min(max_connections_per_address, max_connections)
            ),
            "uncapped_networks": tuple(
                ipaddress.ip_network(p, strict=False) for p in trusted_proxies
            ),
        },
    )
    return {
        "http": protocol,
        # X-Forwarded-For/-Proto only from the trusted proxies (uvicorn's default believes
        # 127.0.0.1: any local client could claim another address in the audit log and the
        # failed-login limit)
        "proxy_headers": bool(trusted_proxies),
        "forwarded_allow_ips": ",".join(trusted_proxies) or None,
        "timeout_keep_alive": KEEP_ALIVE_TIMEOUT_S,
        # an explicit backlog: connections wait in the kernel queue while the loop is busy
        "backlog": 2048,
    }
