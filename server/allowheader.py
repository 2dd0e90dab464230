"""Correct ``Allow`` headers on 405 responses.

When one path has several routes (GET and PUT in separate handlers), Starlette answers a
405 with the methods of the first route only. This middleware rewrites ``Allow`` with
every method the OpenAPI document lists for that path.
"""

from __future__ import annotations

import re

__all__ = ["AllowHeaderMiddleware"]


class AllowHeaderMiddleware:
    def __init__(self, app, fastapi_app):
        self.app = app
        self._fastapi_app = fastapi_app
        self._table: list[tuple[re.Pattern, str]] | None = None

    def _methods_for(self, path: str) -> str | None:
        if self._table is None:
            table = []
            for template, ops in self._fastapi_app.openapi().get("paths", {}).items():
                rx = re.compile("^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)) + "$")
                methods = ", ".join(sorted(m.upper() for m in ops))
                table.append((rx, methods))
            self._table = table
        for rx, methods in self._table:
            if rx.match(path):
                return methods
        return None

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_wrapper(message):
            if message["type"] == "http.response.start" and message.get("status") == 405:
                methods = self._methods_for(scope.get("path", ""))
                if methods:
                    headers = [
                        (k, v) for k, v in message.get("headers", []) if k.lower() != b"allow"
                    ]
                    headers.append((b"allow", methods.encode()))
                    message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_wrapper)
