"""Access control: the bearer token (``AFM_API_TOKEN``) and the Origin checks.

* HTTP: every router except health depends on :func:`require_token`; the docs and
  ``/openapi.json`` stay open. Tokens are compared with :func:`secrets.compare_digest`.
* WebSocket: Starlette's CORS middleware does not cover WebSockets, so
  :func:`websocket_denial` checks the Origin against ``AFM_ALLOWED_ORIGINS`` and the token
  (``Authorization: Bearer …`` header, or a ``bearer.<token>`` subprotocol for browsers)
  before anything is sent.
"""

from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from server.settings import Settings

__all__ = ["require_token", "token_ok", "websocket_denial", "WS_SUBPROTOCOL_PREFIX"]

WS_SUBPROTOCOL_PREFIX = "bearer."

_bearer = HTTPBearer(
    auto_error=False,
    description="Required on every endpoint except health and the docs when AFM_API_TOKEN is set.",
)


def token_ok(expected: str | None, presented: str | None) -> bool:
    """Constant-time comparison; with no token configured everything is allowed."""
    if expected is None:
        return True
    if presented is None:
        return False
    return secrets.compare_digest(presented.encode("utf-8"), expected.encode("utf-8"))


def _settings(request: Request) -> Settings:
    return request.app.state.settings


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    expected = _settings(request).token
    if expected is None:
        return
    presented = None
    if credentials is not None and credentials.scheme.lower() == "bearer":
        presented = credentials.credentials
    if not token_ok(expected, presented):
        raise HTTPException(
            status_code=status.HTTP_401_UNAUTHORIZED,
            detail="missing or invalid bearer token",
            headers={"WWW-Authenticate": "Bearer"},
        )


def _ws_token(ws: WebSocket) -> tuple[str | None, str | None]:
    """(token, subprotocol to echo) from the Authorization header or a subprotocol."""
    auth = ws.headers.get("authorization")
    if auth:
        scheme, _, value = auth.partition(" ")
        if scheme.lower() == "bearer" and value.strip():
            return value.strip(), None
    proto = ws.headers.get("sec-websocket-protocol", "")
    for p in (s.strip() for s in proto.split(",")):
        if p.startswith(WS_SUBPROTOCOL_PREFIX) and len(p) > len(WS_SUBPROTOCOL_PREFIX):
            return p[len(WS_SUBPROTOCOL_PREFIX) :], p
    return None, None


def websocket_denial(ws: WebSocket, settings: Settings) -> tuple[str | None, str | None]:
    """(reason, subprotocol): ``reason`` is None when the client may connect.

    A missing Origin (a script, not a browser) is allowed; a present one must be listed.
    """
    origin = ws.headers.get("origin")
    if origin is not None and origin.rstrip("/") not in settings.allowed_origins:
        return f"origin {origin!r} is not allowed", None
    token, subprotocol = _ws_token(ws)
    if not token_ok(settings.token, token):
        return "missing or invalid bearer token", None
    return None, subprotocol


class OriginCheckMiddleware:
    """Refuse (403) state-changing HTTP requests sent by a page of a foreign origin.

    CORS only stops a foreign page from *reading* responses; a cross-site form POST
    (e.g. ``/scan/start``, a multipart ``/model/fit``) would still act. Browsers send
    ``Origin`` with such requests, so a present Origin must be an allowed one or the API's
    own (``/docs``). Requests without Origin (scripts, the dashboard's server side) pass.
    """

    SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

    def __init__(self, app, allowed_origins):
        self.app = app
        self.allowed = {o.rstrip("/") for o in allowed_origins}

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope.get("method", "GET") not in self.SAFE_METHODS:
            headers = {k: v for k, v in scope.get("headers", [])}
            origin = headers.get(b"origin")
            if origin is not None:
                o = origin.decode("latin-1").rstrip("/")
                host = headers.get(b"host", b"").decode("latin-1")
                own = {f"http://{host}", f"https://{host}"} if host else set()
                if o not in self.allowed and o not in own:
                    body = b'{"detail":"origin not allowed"}'
                    await send(
                        {
                            "type": "http.response.start",
                            "status": 403,
                            "headers": [
                                (b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                            ],
                        }
                    )
                    await send({"type": "http.response.body", "body": body})
                    return
        await self.app(scope, receive, send)
