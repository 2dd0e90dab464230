"""Helpers for tests and benchmarks: an app on a temporary data dir with a fast backend."""

from __future__ import annotations

from pathlib import Path

from server.app import create_app
from server.scanner.linear import LinearBackend
from server.settings import Settings

__all__ = ["make_app", "recv", "TOKEN"]

TOKEN = "test-token-0123456789abcdef"


def make_app(data_dir: str | Path, backend=None, **settings):
    """``create_app`` with ``data_dir``, a fast speed factor and (default) the linear backend."""
    settings.setdefault("speed_factor", 500.0)
    s = Settings(data_dir=Path(data_dir), **settings)
    return create_app(s, backend=backend if backend is not None else LinearBackend())


def recv(ws, allow_fault: bool = False) -> dict:
    """The next stream message; a scanner fault fails the test instead of hanging it."""
    m = ws.receive_json()
    if not allow_fault and m.get("type") == "scan" and m["scan"].get("state") == "fault":
        raise AssertionError(f"scanner faulted: {m['scan'].get('fault')}")
    return m
