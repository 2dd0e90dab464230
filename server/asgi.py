"""A JSON error answered straight from ASGI middleware (before the app sees the request)."""

from __future__ import annotations

import json

__all__ = ["send_detail"]


async def send_detail(
    send, status: int, detail: str, *, close: bool = False, kind: str = "http"
) -> None:
    """Send ``{"detail": detail}`` with ``status``: a whole response (``content-type``,
    ``content-length``; ``connection: close`` with ``close``). ``kind`` "websocket.http"
    is the denial response of a WebSocket handshake."""
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if close:
        headers.append((b"connection", b"close"))
    await send({"type": f"{kind}.response.start", "status": status, "headers": headers})
    await send({"type": f"{kind}.response.body", "body": body})
