"""Helpers shared by several test modules (``from tests.helpers import …``).

* :func:`wait_until` — poll a condition with a deadline;
* :func:`frame_lines` — the ``line`` messages of one frame from a ``/stream`` WebSocket;
* :func:`serving_daemon` — a :class:`bridge.daemon.BridgeDaemon` served on its own event
  loop thread;
* :func:`screenshot` — a browser test's screenshot under ``test-artifacts/``;
* :func:`ws_handshake` — a raw viser WebSocket handshake from a chosen source address.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from pathlib import Path

from frontend.testing import ARTIFACTS_DIR


def wait_until(pred, timeout_s: float, step_s: float = 0.01) -> bool:
    """True as soon as ``pred()`` is true, False when ``timeout_s`` passed first."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return True
        time.sleep(step_s)
    return False


def frame_lines(ws) -> tuple[list[dict], dict]:
    """Read ``ws`` (a ``/stream`` WebSocket) up to the next ``frame`` message: the ``line``
    messages before it, in order, and the frame message. A scanner fault fails the test
    (:func:`server.testing.recv`)."""
    from server.testing import recv

    lines: list[dict] = []
    while True:
        m = recv(ws)
        if m["type"] == "line":
            lines.append(m)
        elif m["type"] == "frame":
            return lines, m


@contextlib.contextmanager
def serving_daemon(daemon, timeout_s: float = 10.0):
    """Serve ``daemon`` (a :class:`bridge.daemon.BridgeDaemon`) on a fresh event loop in a
    daemon thread; stop it and the loop on exit (each step within ``timeout_s``)."""
    loop = asyncio.new_event_loop()
    ready = threading.Event()

    def run():
        asyncio.set_event_loop(loop)
        loop.run_until_complete(daemon.start())
        ready.set()
        loop.run_forever()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert ready.wait(timeout_s)
    try:
        yield daemon
    finally:
        asyncio.run_coroutine_threadsafe(daemon.stop(), loop).result(timeout_s)
        loop.call_soon_threadsafe(loop.stop)
        t.join(timeout_s)


def screenshot(page, name: str, *, full_page: bool = True) -> Path:
    """Save ``page`` as ``test-artifacts/<name>.png``; the path."""
    path = ARTIFACTS_DIR / f"{name}.png"
    page.screenshot(path=str(path), full_page=full_page)
    return path


def put_scan(stack, scan_rate_hz: float, pixels: int, seed: int) -> None:
    """``PUT /scan`` (2.4 µm) on a browser test's stack (:func:`frontend.testing.start_stack`);
    asserts that the API took it."""
    import httpx

    settings = {"scan_rate_hz": scan_rate_hz, "scan_size_um": 2.4, "pixels": pixels, "seed": seed}
    r = httpx.put(stack.api("/scan"), json=settings, timeout=20)
    assert r.status_code == 200, r.text


def fit_example_frf_in_the_page(page, poles: str = "4"):
    """In the Model tab: upload the packaged CubeSpec FRF, set the poles, press Fit and wait
    (60 s at most) for "Fit done"; the FRF file (an importlib resource)."""
    from importlib.resources import files

    from frontend.testing import open_tab

    csv = files("afmcore") / "data" / "cubespec-fsm-g11-frf.csv"
    open_tab(page, "Model")
    page.locator("input[type=file]").first.set_input_files(str(csv))
    page.get_by_text("Uploaded cubespec", exact=False).wait_for()
    auto = page.get_by_label("Choose the order", exact=True)
    was_auto = auto.is_checked()
    if was_auto:  # the poles asked for, not the order chosen from the data
        auto.uncheck()
    page.get_by_label("Poles (count)", exact=True).fill(poles)
    page.get_by_role("button", name="Fit", exact=True).click()
    page.get_by_text("Fit done", exact=False).wait_for(timeout=60_000)
    if was_auto:  # the panel's state is the server's, shared with the tests that follow
        auto.check()
    return csv


@contextlib.contextmanager
def serving_app(app, timeout_s: float = 20.0, **uvicorn_options):
    """Serve the ASGI ``app`` with uvicorn on a free loopback port, in a daemon thread (the
    app's lifespan runs); yields (port, uvicorn.Server) and stops it on exit.
    ``uvicorn_options`` go to ``uvicorn.Config`` (e.g. :func:`server.httpserver.uvicorn_options`)."""
    import socket

    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    uvicorn_options.setdefault("log_level", "error")
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, **uvicorn_options))
    t = threading.Thread(target=server.run, daemon=True)
    t.start()
    if not wait_until(lambda: server.started or not t.is_alive(), timeout_s) or not server.started:
        server.should_exit = True
        raise AssertionError("uvicorn did not start")
    try:
        yield port, server
    finally:
        server.should_exit = True
        t.join(timeout_s)


def twin_large_signal_bounds_db(profile: dict, scan_size_um: float) -> tuple[float, float]:
    """Bounds on the gate's large-signal allowance (dB) for the default twin's piezo, from
    its hysteresis parameters (density c, linear weight w₀, largest threshold r_max), not
    from :mod:`server.safety`: at least Rayleigh's law 20·log10(1 + (c/w₀)·min(a, r_max)),
    a = half the scan / k_x (``profile``'s position DC gain), at most the saturated
    20·log10(1 + c·r_max/w₀) (×1.48)."""
    import math

    from afmcore.models import ScannerProfile
    from afmcore.twin.profile import default_twin_profile

    h = default_twin_profile().hysteresis
    k_x = abs(float(ScannerProfile.from_dict(profile).g_position.dc_gain()))
    a_v = 0.5 * scan_size_um / k_x
    lo = 20.0 * math.log10(1.0 + h.density_per_v / h.linear_weight * min(a_v, h.r_max_v))
    hi = 20.0 * math.log10(1.0 + h.density_per_v * h.r_max_v / h.linear_weight)
    return lo, hi


def x_axis(controller: dict) -> dict:
    """A controller body without its ``z`` section: what an x auto-tune certifies (its
    ``controller`` has no z; applying it keeps the active z loop, issue 21)."""
    return {k: v for k, v in controller.items() if k != "z"}


def ws_handshake(
    port: int,
    *,
    source: str = "127.0.0.1",
    host: str | None = None,
    origin: str | None = None,
    cookie: str | None = None,
):
    """A raw viser WebSocket opening handshake to the dashboard (or a proxy in front of it)
    on loopback ``port``, from ``source``; returns (the socket, left open: close it, and
    the response's status line, a newline and the start of its body). ``host`` defaults to
    ``127.0.0.1:port`` and ``origin`` to that page's own."""
    import base64
    import os
    import socket

    import viser

    host = host or f"127.0.0.1:{port}"
    lines = [
        "GET / HTTP/1.1",
        f"Host: {host}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        f"Sec-WebSocket-Key: {base64.b64encode(os.urandom(16)).decode()}",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}",
        f"Origin: {origin or 'http://' + host}",
    ]
    if cookie is not None:
        lines.append(f"Cookie: {cookie}")
    s = socket.socket()
    s.bind((source, 0))
    s.settimeout(10)
    s.connect(("127.0.0.1", port))
    s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(4096)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    status = head.split(b"\r\n", 1)[0].decode()
    if not status.startswith("HTTP/1.1 101"):  # a refusal: read its short body
        length = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        for _ in range(20):  # bounded; a proxy may keep the connection open after it
            if len(body) >= length:
                break
            chunk = s.recv(4096)
            if not chunk:
                break
            body += chunk
    return s, status + "\n" + body.decode(errors="replace")


def start_serve_forked(data_dir, env: dict, timeout_s: float, headers: dict | None = None):
    """:func:`server.testing.start_serve` (``afmtune serve --no-ui`` on ``data_dir``, a free
    port; (process, API base URL) once ``/health`` answers 200), the process forked from
    this test process's fork server (:func:`frontend.testing.fork_server`: a fresh process
    without the imports' start-up). ``env`` may differ from this process's environment in
    ``AFM_*`` and PYTHONPATH (to this checkout) only; otherwise a plain subprocess starts."""
    import os
    import tempfile

    from frontend.testing import FORK_ENV, fork_server, free_port
    from server.testing import ROOT, start_serve, wait_for_health

    def same(e: dict) -> dict:
        skip = ("PYTEST_CURRENT_TEST", "PYTHONPATH", "PYTHONUNBUFFERED")
        return {k: v for k, v in e.items() if not k.startswith("AFM_") and k not in skip}

    if os.environ.get(FORK_ENV, "1") == "0":
        return start_serve(data_dir, env, timeout_s, headers)
    forks = fork_server()
    here = os.path.abspath(forks.env.get("PYTHONPATH", ".")) if forks else ""
    if (
        forks is None
        or same(env) != same(forks.env)
        or os.path.abspath(env.get("PYTHONPATH", here)) != here
    ):
        return start_serve(data_dir, env, timeout_s, headers)
    port = free_port()
    log_dir = tempfile.TemporaryDirectory(prefix="afmtune-serve-")
    log = Path(log_dir.name) / "serve.log"
    argv = ["serve", "--no-ui", "--port", str(port), "--data-dir", str(data_dir)]
    p = forks.spawn(argv + ["--log-level", "warning"], env, str(log), str(ROOT))
    p.log_dir = log_dir  # removed with the process object
    url = f"http://127.0.0.1:{port}/api/v1"
    wait_for_health(p, url, timeout_s, headers, lambda: log.read_text()[-2000:])
    return p, url
