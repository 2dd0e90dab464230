"""The dashboard's front door: Host and Origin checks, and a login when the API asks for tokens.

Every HTTP request and WebSocket handshake on the dashboard's port passes
:meth:`LoginGate.check` first (viser serves its page and its WebSocket on one port, through
the ``websockets`` library's ``process_request`` hook; :func:`frontend.viser_ext.gated_server`
installs the gate there):

1. **Host** must be loopback, the bind address, the address the connection arrived on, or
   one of ``AFM_ALLOWED_HOSTS`` (the API's rule, :mod:`server.security`) — else 400. A page
   that re-binds its DNS name to 127.0.0.1 (DNS rebinding) gets nothing.
2. **Origin**, when present (browsers send it on every WebSocket), must be this page's own
   (``http(s)://<Host>``) or one of ``AFM_ALLOWED_ORIGINS`` — else 403.
3. When the API requires tokens: ``GET /login`` with ``Authorization: Basic
   base64(name:token)`` (sent by the login form's script, so the token is never in a URL)
   checks the token with the API (``GET /api/v1/users/me``: the name must match) and sets
   an HttpOnly, SameSite=Strict cookie holding a signed, expiring session id;
   ``/logout`` ends the session. Without a valid session the page is the login form and
   the WebSocket handshake is refused (403).
4. Failed logins are limited per client address and per user name
   (:mod:`server.login_limit`: 5 within 60 s by default, ``AFM_LOGIN_MAX_FAILURES``,
   ``AFM_LOGIN_WINDOW_S``): the next try gets 429 with ``Retry-After`` and a message the
   login form shows, before the token is checked; a success resets both. A 429 of the API
   itself is passed on the same way.

The cookie (``AFM_COOKIE_SECURE=auto|on|off``, :func:`cookie_attributes`) is always
``HttpOnly; SameSite=Strict; Path=/``, and ``Secure`` when the page is served over HTTPS:
``on`` always, ``off`` never, ``auto`` (the default) when the connection is TLS or its
peer is a trusted proxy (``AFM_TRUSTED_PROXIES``) that says ``X-Forwarded-Proto: https``.
A trusted proxy's ``X-Forwarded-For`` (its last address) is also the client address the
login limit counts; anyone else's forwarded headers are ignored.

The session keeps the user's token in this process's memory only; the dashboard sends the
changes of that browser with it (:mod:`frontend.acting`).
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import hmac
import html
import http
import ipaddress
import secrets
import threading
import time
from collections.abc import Callable, Iterable
from http.cookies import CookieError, SimpleCookie

from websockets.datastructures import Headers
from websockets.http11 import Response

from frontend.acting import ACTING, Session

__all__ = [
    "COOKIE",
    "COOKIE_SECURE_MODES",
    "LoginGate",
    "LoginRefused",
    "LoginThrottled",
    "SESSION_MAX_AGE_S",
    "Sessions",
    "authorize",
    "cookie_attributes",
    "parse_trusted_proxies",
]

COOKIE = "afmtune_session"
SESSION_MAX_AGE_S = 8 * 3600
LOOPBACK_HOSTS = frozenset({"localhost", "127.0.0.1", "::1"})
_WILDCARD = frozenset({"", "0.0.0.0", "::"})
#: requests the dashboard may send without a logged-in user: reads, and the one write that
#: only computes (POST /analysis: the server lets an observer send it too)
_READ_METHODS = frozenset({"GET", "HEAD"})
_COMPUTE_ONLY = frozenset({("POST", "/analysis")})


#: the values of AFM_COOKIE_SECURE
COOKIE_SECURE_MODES = ("auto", "on", "off")


class LoginRefused(Exception):
    """A login the API did not confirm (the message says why, for the login form).
    ``counts``: a wrong name or token (a failed login the limit counts), not a check that
    could not be made (the API down)."""

    def __init__(self, message: str, counts: bool = True) -> None:
        super().__init__(message)
        self.counts = counts


class LoginThrottled(LoginRefused):
    """The API itself refused the check with 429 (its own failed-login limit)."""

    def __init__(self, message: str, retry_after_s: int) -> None:
        super().__init__(message, counts=False)
        self.retry_after_s = retry_after_s


def parse_trusted_proxies(items: Iterable[str]) -> tuple:
    """AFM_TRUSTED_PROXIES' items as IP networks; ValueError naming the setting and the
    item that is not an address or network."""
    nets = []
    for item in items:
        try:
            nets.append(ipaddress.ip_network(item.strip(), strict=False))
        except ValueError:
            raise ValueError(
                f"AFM_TRUSTED_PROXIES: {item!r} is not an IP address or network "
                "(e.g. 10.0.0.5, 172.16.0.0/12)"
            ) from None
    return tuple(nets)


def _is_trusted(peer: str, proxies: tuple) -> bool:
    try:
        ip = ipaddress.ip_address(peer)
    except ValueError:
        return False
    return any(ip in net for net in proxies)


def cookie_attributes(mode: str, https: bool) -> str:
    """The session cookie's attributes for AFM_COOKIE_SECURE ``mode`` on a page served over
    HTTPS or not: ``HttpOnly; SameSite=Strict; Path=/``, with ``; Secure`` when ``mode`` is
    ``on``, or ``auto`` and ``https``."""
    if mode not in COOKIE_SECURE_MODES:
        raise ValueError(f"AFM_COOKIE_SECURE: expected auto, on or off, got {mode!r}")
    secure = mode == "on" or (mode == "auto" and https)
    return "HttpOnly; SameSite=Strict; Path=/" + ("; Secure" if secure else "")


class Sessions:
    """Logged-in browsers: a random session id per login, its cookie signed with a key of
    this process (so sessions end when the dashboard restarts) and valid
    :data:`SESSION_MAX_AGE_S`."""

    def __init__(self, max_age_s: float = SESSION_MAX_AGE_S) -> None:
        self.max_age_s = max_age_s
        self._key = secrets.token_bytes(32)
        self._by_sid: dict[str, Session] = {}
        self._lock = threading.Lock()

    def _sign(self, text: str) -> str:
        return hmac.new(self._key, text.encode("ascii"), hashlib.sha256).hexdigest()

    def create(self, name: str, role: str, token: str) -> tuple[Session, str]:
        """A new session and its cookie value ``sid.expires.signature``."""
        sid = secrets.token_urlsafe(24)
        expires = int(time.time() + self.max_age_s)
        s = Session(sid=sid, name=name, role=role, token=token, expires_s=float(expires))
        with self._lock:
            now = time.time()
            for k in [k for k, v in self._by_sid.items() if v.expires_s <= now]:
                del self._by_sid[k]
            self._by_sid[sid] = s
        body = f"{sid}.{expires}"
        return s, f"{body}.{self._sign(body)}"

    def from_cookie_value(self, value: str | None) -> Session | None:
        """The live session of a cookie value; None when unsigned, expired or ended."""
        if not value or value.count(".") != 2:
            return None
        sid, expires, sig = value.split(".")
        if not hmac.compare_digest(sig, self._sign(f"{sid}.{expires}")):
            return None
        if not expires.isdigit() or int(expires) <= time.time():
            return None
        with self._lock:
            s = self._by_sid.get(sid)
        return s if s is not None and s.expires_s > time.time() else None

    def from_headers(self, headers) -> Session | None:
        """The session of a request's ``Cookie`` header(s)."""
        for raw in headers.get_all("Cookie") if hasattr(headers, "get_all") else []:
            try:
                jar = SimpleCookie(raw)
            except CookieError:
                continue
            if COOKIE in jar:
                s = self.from_cookie_value(jar[COOKIE].value)
                if s is not None:
                    return s
        return None

    def newest_token(self) -> str | None:
        """The token of the newest live session (None without one)."""
        now = time.time()
        with self._lock:
            live = [s for s in self._by_sid.values() if s.expires_s > now]
        return max(live, key=lambda s: s.expires_s).token if live else None

    def end(self, sid: str) -> None:
        with self._lock:
            self._by_sid.pop(sid, None)


def host_name(header: str) -> str | None:
    """The host of a Host header, lower case, without port (the API's parser)."""
    from server.security import host_name as parse  # pure: a regex and ipaddress

    return parse(header)


def allowed_hosts(extra: Iterable[str], bind: str) -> frozenset[str]:
    """Loopback names, ``extra`` (AFM_ALLOWED_HOSTS) and the bind address (not a
    wildcard), normalised like the API's."""
    names = set(LOOPBACK_HOSTS)
    for h in [*extra, bind]:
        n = host_name(h.strip()) if h.strip() else None
        if n is not None and n not in _WILDCARD:
            names.add(n)
    return frozenset(names)


def _response(status: int, body: str, headers: dict | None = None) -> Response:
    payload = body.encode("utf-8")
    h = Headers(
        {
            "Content-Type": "text/html; charset=utf-8"
            if body.startswith("<")
            else "text/plain; charset=utf-8",
            "Content-Length": str(len(payload)),
            "Cache-Control": "no-store",
            "X-Frame-Options": "DENY",
            "Content-Security-Policy": "frame-ancestors 'none'",
            "X-Content-Type-Options": "nosniff",
        }
    )
    for k, v in (headers or {}).items():
        h[k] = v
    return Response(status, http.HTTPStatus(status).phrase, h, payload)


class LoginGate:
    """The checks in front of viser's page and WebSocket (module docstring).

    ``verify(name, token) -> role`` asks the API (raises :class:`LoginRefused`);
    ``required()`` is True when the API asks for tokens (then a login is needed), None
    while that is not known yet (the dashboard has not reached the API): the gate then
    waits up to :attr:`settle_s` for the answer and, without one, asks for a login."""

    settle_s = 10.0

    def __init__(
        self,
        sessions: Sessions,
        verify: Callable[[str, str], str],
        required: Callable[[], bool],
        *,
        hosts: frozenset[str],
        origins: Iterable[str] = (),
        on_logout: Callable[[str], None] | None = None,
        limiter=None,
        cookie_secure: str = "auto",
        trusted_proxies: Iterable[str] = (),
    ) -> None:
        """``on_logout(sid)`` runs before a session ends (the dashboard closes the
        WebSockets of that session's browsers). ``limiter``: the failed-login limit (a
        :class:`server.login_limit.LoginLimiter`; default 5 within 60 s);
        ``cookie_secure``: AFM_COOKIE_SECURE; ``trusted_proxies``: AFM_TRUSTED_PROXIES'
        addresses or networks (module docstring)."""
        from server.login_limit import LoginLimiter  # pure: no web framework

        cookie_attributes(cookie_secure, False)  # a bad mode is refused here, naming it
        self.cookie_secure = cookie_secure
        self.trusted_proxies = parse_trusted_proxies(trusted_proxies)
        self.limiter = limiter if limiter is not None else LoginLimiter()
        self.on_logout = on_logout
        self.sessions = sessions
        self.verify = verify
        self.required = required
        self.hosts = hosts
        self.origins = frozenset(o.rstrip("/") for o in origins)

    async def check(self, connection, request, inner) -> Response | None:
        """``process_request``: a refusal or login response, else ``inner``'s answer (the
        page's files; None lets a WebSocket handshake go on)."""
        headers = request.headers
        hosts = headers.get_all("Host")
        if len(hosts) != 1:
            return _response(400, "exactly one Host header is required")
        name = host_name(hosts[0])
        local = connection.local_address[0] if connection.local_address else ""
        if name is None or (name not in self.hosts and name != host_name(str(local))):
            return _response(
                400,
                f"Host header {hosts[0][:100]!r} is not allowed: this dashboard answers to "
                "localhost, 127.0.0.1, [::1] and the names in AFM_ALLOWED_HOSTS",
            )
        origin = headers.get("Origin")
        if origin is not None:
            o = origin.rstrip("/")
            if o not in self.origins and o not in (f"http://{hosts[0]}", f"https://{hosts[0]}"):
                return _response(403, f"origin {origin[:100]!r} is not allowed")
        path = request.path.partition("?")[0]
        is_ws = headers.get("Upgrade", "").lower() == "websocket"
        if not await self._login_needed():
            if path in ("/login", "/logout"):
                return _response(303, "", {"Location": "/"})
            return inner(connection, request) if inner is not None else None
        if path == "/login" and not is_ws:
            return await self._login(headers, *self._client(connection, headers))
        if path == "/logout" and not is_ws:
            s = self.sessions.from_headers(headers)
            if s is not None:
                if self.on_logout is not None:
                    self.on_logout(s.sid)
                self.sessions.end(s.sid)
            return _response(
                303,
                "",
                {
                    "Location": "/",
                    "Set-Cookie": f"{COOKIE}=; {self._cookie_attrs(connection, headers)}; "
                    "Max-Age=0",
                },
            )
        if self.sessions.from_headers(headers) is not None:
            return inner(connection, request) if inner is not None else None
        if is_ws:
            return _response(403, "log in first: this dashboard needs a user (see /)")
        return _response(200 if path in ("/", "/index.html") else 401, LOGIN_PAGE)

    async def _login_needed(self) -> bool:
        deadline = time.monotonic() + self.settle_s
        while (known := self.required()) is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return known is not False  # unknown: fail closed

    def _client(self, connection, headers) -> tuple[str, bool]:
        """(client address, served over HTTPS) of a request: the peer's, or a trusted
        proxy's ``X-Forwarded-For`` (its last address) and ``X-Forwarded-Proto``."""
        remote = connection.remote_address
        peer = str(remote[0]) if remote else ""
        transport = getattr(connection, "transport", None)
        https = transport is not None and transport.get_extra_info("ssl_object") is not None
        if self.trusted_proxies and _is_trusted(peer, self.trusted_proxies):
            fwd = [a.strip() for a in ",".join(headers.get_all("X-Forwarded-For")).split(",")]
            if fwd and fwd[-1]:
                peer = fwd[-1]
            protos = headers.get_all("X-Forwarded-Proto")
            if protos:
                https = protos[-1].split(",")[-1].strip().lower() == "https"
        return peer, https

    def client_address(self, connection, request) -> str:
        """The client address a request counts against (the failed-login limit, the
        dashboard's WebSockets per address): the peer's, or a trusted proxy's
        ``X-Forwarded-For``."""
        return self._client(connection, request.headers)[0]

    def _cookie_attrs(self, connection, headers) -> str:
        return cookie_attributes(self.cookie_secure, self._client(connection, headers)[1])

    async def _login(self, headers, address: str = "", https: bool = False) -> Response:
        auth = headers.get("Authorization", "")
        scheme, _, value = auth.partition(" ")
        try:
            text = base64.b64decode(value.strip(), validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError):
            text = ""
        name, sep, token = text.rpartition(":")
        if scheme.lower() != "basic" or not sep or not name or not token:
            return _response(400, "send the user name and token (the login form does)")
        from server.login_limit import Throttled, limit_keys

        keys = limit_keys(address, name)
        try:
            self.limiter.check(keys)
        except Throttled as exc:
            return _response(429, str(exc), {"Retry-After": str(exc.retry_after_s)})
        try:
            role = await asyncio.to_thread(self.verify, name, token)
        except LoginThrottled as exc:
            return _response(429, str(exc), {"Retry-After": str(exc.retry_after_s)})
        except LoginRefused as exc:
            if exc.counts:
                self.limiter.failed(keys)
            return _response(401, str(exc))
        self.limiter.succeeded(keys)
        _s, cookie = self.sessions.create(name, role, token)
        return _response(
            200,
            f"logged in as {name} ({role})",
            {
                "Set-Cookie": (
                    f"{COOKIE}={cookie}; {cookie_attributes(self.cookie_secure, https)}; "
                    f"Max-Age={int(self.sessions.max_age_s)}"
                )
            },
        )


def authorize(
    method: str, path: str, required: bool, session: Session | None = None
) -> dict | None:
    """Headers for one API request of the dashboard: the acting user's token
    (:data:`~frontend.acting.ACTING`) when a browser user is behind it; None (the
    dashboard's own token) for reads otherwise. With ``required`` (the API asks for
    tokens), a change without a logged-in user is refused here (:class:`PermissionError`),
    never sent with the dashboard's own token."""
    s = session if session is not None else ACTING.get()
    if s is not None:
        if s.expires_s <= time.time():
            raise PermissionError(f"the session of {s.name!r} expired: reload the page and log in")
        return {"Authorization": f"Bearer {s.token}"}
    if (
        required
        and method.upper() not in _READ_METHODS
        and (method.upper(), path) not in _COMPUTE_ONLY
    ):
        raise PermissionError(f"{method} {path}: log in to change anything")
    return None


LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>AFMTune · log in</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
body{font-family:system-ui,sans-serif;background:#f4f6f9;margin:0;display:flex;
  align-items:center;justify-content:center;min-height:100vh;color:#222}
form{background:#fff;padding:2em 2.2em;border-radius:10px;box-shadow:0 2px 12px #0002;width:22em}
h1{font-size:1.3em;margin:0 0 .3em;color:#195faa} p{font-size:.9em;color:#555}
label{display:block;margin:.9em 0 .3em;font-size:.9em}
input{width:100%;box-sizing:border-box;padding:.5em;font-size:1em;border:1px solid #bbb;border-radius:5px}
button{margin-top:1.3em;width:100%;padding:.6em;font-size:1em;background:#195faa;color:#fff;
  border:0;border-radius:5px;cursor:pointer}
button:disabled{background:#8ea6c2;cursor:not-allowed}
#msg{color:#b00020;min-height:1.2em;margin-top:.8em;font-size:.9em}
</style></head><body>
<form id="login" autocomplete="off">
<h1>AFMTune</h1>
<p>This dashboard drives a scanner: log in with your user name and token
(<code>afmtune users add NAME --role ROLE</code> makes one).</p>
<label for="name">User name</label><input id="name" name="name" required autofocus>
<label for="token">Token</label><input id="token" name="token" type="password" required>
<button type="submit">Log in</button>
<div id="msg" role="alert"></div>
</form>
<script>
document.getElementById('login').addEventListener('submit', async (ev) => {
  ev.preventDefault();
  const name = document.getElementById('name').value;
  const token = document.getElementById('token').value;
  const msg = document.getElementById('msg');
  msg.textContent = 'checking…';
  const bytes = new TextEncoder().encode(name + ':' + token);
  const basic = btoa(String.fromCharCode(...bytes));
  try {
    const r = await fetch('/login', {headers: {'Authorization': 'Basic ' + basic},
                                     credentials: 'same-origin', cache: 'no-store'});
    if (r.ok) { location.replace('/'); return; }
    msg.textContent = await r.text();
    const wait = r.status === 429 ? parseInt(r.headers.get('Retry-After') || '0', 10) : 0;
    if (wait > 0) {  // too many failed logins: the button waits as long as the server asks
      const button = document.querySelector('#login button');
      button.disabled = true;
      setTimeout(() => { button.disabled = false; }, wait * 1000);
    }
  } catch (e) { msg.textContent = 'the dashboard did not answer (' + e + ')'; }
});
</script></body></html>
"""


def user_html(session: Session) -> str:
    """The per-browser "logged in as" line with its Log out link."""
    can = "can change the scanner" if session.can_change else "watches; changes are refused"
    return (
        f"<div id='afm-user' data-user='{html.escape(session.name, quote=True)}' "
        f"data-role='{session.role}' style='font-size:0.85em;padding:2px 0'>"
        f"Logged in as <b>{html.escape(session.name)}</b> ({session.role}: {can}) · "
        "<a href='/logout'>Log out</a></div>"
    )
