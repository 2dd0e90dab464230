"""Helpers for tests and benchmarks: an app on a temporary data dir with a fast backend."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from server.app import create_app
from server.scanner.base import BackendError
from server.scanner.linear import LinearBackend
from server.settings import ServerSettings

__all__ = ["RecordingBackend", "make_app", "recv", "serve_env", "start_serve", "TOKEN"]

TOKEN = "test-token-0123456789abcdef"


class RecordingBackend(LinearBackend):
    """The linear backend, recording for tests: each line's command (``seen_commands``,
    the last 500–1000), the aborts; ``fail_after_lines`` injects a BackendError after that
    many lines, ``compute_delay_s`` sleeps before each line (a slow scanner)."""

    def __init__(self, *, fail_after_lines: int | None = None, compute_delay_s: float = 0.0, **kw):
        super().__init__(**kw)
        self.fail_after_lines = fail_after_lines
        self.compute_delay_s = float(compute_delay_s)
        self.seen_commands: list = []
        self.aborts = 0

    def run_line(self, cmd):
        if self.fail_after_lines is not None and len(self.seen_commands) >= self.fail_after_lines:
            raise BackendError(f"injected failure after {self.fail_after_lines} lines")
        if self.compute_delay_s:
            time.sleep(self.compute_delay_s)
        self.seen_commands.append(cmd)
        if len(self.seen_commands) > 1000:
            del self.seen_commands[:500]
        return super().run_line(cmd)

    def abort(self) -> None:
        self.aborts += 1
        super().abort()


def make_app(data_dir: str | Path, backend=None, **settings):
    """``create_app`` with ``data_dir``, a fast speed factor and (default) the linear backend."""
    settings.setdefault("speed_factor", 500.0)
    s = ServerSettings(data_dir=Path(data_dir), **settings)
    return create_app(s, backend=backend if backend is not None else LinearBackend())


def recv(ws, allow_fault: bool = False) -> dict:
    """The next stream message; a scanner fault fails the test instead of hanging it."""
    m = ws.receive_json()
    if not allow_fault and m.get("type") == "scan" and m["scan"].get("state") == "fault":
        raise AssertionError(f"scanner faulted: {m['scan'].get('fault')}")
    return m


ROOT = Path(__file__).resolve().parents[1]


def serve_env(**extra: str) -> dict:
    """The environment for an ``afmtune serve`` subprocess: this one without any ``AFM_*``
    setting, this checkout first on PYTHONPATH, plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("AFM_")}
    return dict(env, PYTHONPATH=str(ROOT), **extra)


def start_serve(
    data_dir: Path, env: dict, timeout_s: float, headers: dict | None = None
) -> tuple[subprocess.Popen, str]:
    """``afmtune serve --no-ui`` on ``data_dir`` and a free loopback port, returned as
    (process, API base URL) once ``/health`` answers 200; an early exit (with the end of
    its stderr) or no answer within ``timeout_s`` (the process killed) is an AssertionError."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [sys.executable, "-m", "afmtune", "serve", "--no-ui", "--port", str(port)]
    cmd += ["--data-dir", str(data_dir), "--log-level", "warning"]
    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}/api/v1"
    wait_for_health(p, url, timeout_s, headers, lambda: p.stderr.read()[-2000:])
    return p, url


def wait_for_health(p, url: str, timeout_s: float, headers: dict | None, log_tail) -> None:
    """Return once ``url``'s ``/health`` answers 200; an early exit of the server process
    ``p`` (with ``log_tail()``, the end of its log) or no answer within ``timeout_s`` (the
    process killed) is an AssertionError."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if p.poll() is not None:
            raise AssertionError(f"serve exited with {p.returncode}: {log_tail()}")
        try:
            if httpx.get(url + "/health", headers=headers, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    p.kill()
    p.wait()
    raise AssertionError("server did not come up")
