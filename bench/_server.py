"""The benchmarks' own API server: ``afmtune serve --no-ui`` on a free loopback port.

:func:`served_api` starts it in a subprocess (temporary data directory, the given speed
factor, no token, its output on our stderr so that a benchmark's stdout stays pure JSON),
waits until ``GET /health`` answers and stops it with SIGINT on exit (killed after 30 s).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class ServedApi:
    port: int
    base: str  # http://127.0.0.1:<port>/api/v1
    process: subprocess.Popen


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_up(base: str, timeout_s: float = 60.0) -> bool:
    """True once ``GET base/health`` answers 200, False after ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            if httpx.get(base + "/health", timeout=1.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    return False


@contextlib.contextmanager
def served_api(speed_factor: float, data_prefix: str):
    """The running server (:class:`ServedApi`); RuntimeError when it does not answer
    within 60 s."""
    port = free_port()
    base = f"http://127.0.0.1:{port}/api/v1"
    data = tempfile.mkdtemp(prefix=data_prefix)
    env = dict(os.environ, PYTHONPATH=str(ROOT), AFM_SPEED_FACTOR=str(speed_factor))
    env.pop("AFM_API_TOKEN", None)
    server = subprocess.Popen(
        [sys.executable, "-m", "afmtune", "serve", "--no-ui", "--port", str(port),
         "--data-dir", data, "--log-level", "warning"],
        env=env,
        stdout=sys.stderr,  # keep our stdout pure JSON
    )  # fmt: skip
    try:
        if not wait_up(base):
            raise RuntimeError("server did not come up")
        yield ServedApi(port, base, server)
    finally:
        server.send_signal(signal.SIGINT)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
