"""``afmtune ui --api URL [--port 8080] [--token …] [--host 127.0.0.1]``: the dashboard alone.

It talks to a running API (``afmtune serve``) over HTTP and its WebSocket only. The token
can also come from ``AFM_API_TOKEN`` (which is how ``afmtune serve`` hands it over, so it
never shows in the process list); ``--token`` overrides it.
"""

from __future__ import annotations

import argparse
import os
import sys
from urllib.parse import urlsplit


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--api",
        default=os.environ.get("AFM_API_URL", "http://127.0.0.1:8000"),
        metavar="URL",
        help="base URL of the API (default http://127.0.0.1:8000, or AFM_API_URL)",
    )
    parser.add_argument("--port", type=int, default=8080, help="dashboard port (default 8080)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="dashboard bind address (default 127.0.0.1)"
    )
    parser.add_argument(
        "--token",
        default=None,
        help="API bearer token (default: the AFM_API_TOKEN environment variable)",
    )
    parser.add_argument("--verbose", action="store_true", help="viser's own log output")


def run(args) -> int:
    parts = urlsplit(args.api)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        print(
            f"afmtune ui: --api: expected a URL like http://127.0.0.1:8000, got {args.api!r}",
            file=sys.stderr,
        )
        return 2
    if not (1 <= args.port <= 65535):
        print(f"afmtune ui: --port: must be in [1, 65535], got {args.port}", file=sys.stderr)
        return 2
    try:
        login = _login_options()
    except ValueError as exc:
        print(f"afmtune ui: {exc}", file=sys.stderr)
        return 2
    token = args.token or os.environ.get("AFM_API_TOKEN") or None
    _exit_with_parent(os.environ.get("AFM_PARENT_PID"))
    from frontend.app import run_dashboard

    print(f"afmtune ui: dashboard on http://{args.host}:{args.port} (API {args.api})", flush=True)
    run_dashboard(
        args.api,
        port=args.port,
        host=args.host,
        token=token,
        block=True,
        verbose=args.verbose,
        extra_hosts=_env_list("AFM_ALLOWED_HOSTS"),
        extra_origins=_env_list("AFM_ALLOWED_ORIGINS"),
        **login,
    )
    return 0


def _login_options() -> dict:
    """The dashboard's login settings from the environment (the API's names):
    AFM_COOKIE_SECURE, AFM_TRUSTED_PROXIES, AFM_LOGIN_MAX_FAILURES, AFM_LOGIN_WINDOW_S,
    AFM_MAX_WEBSOCKETS_PER_ADDRESS (the dashboard's port caps its WebSockets as the API does);
    ValueError naming the variable when one is bad."""
    import math

    from frontend.login import COOKIE_SECURE_MODES, parse_trusted_proxies

    mode = os.environ.get("AFM_COOKIE_SECURE", "auto").strip().lower() or "auto"
    if mode not in COOKIE_SECURE_MODES:
        raise ValueError(f"AFM_COOKIE_SECURE: expected auto, on or off, got {mode!r}")
    proxies = _env_list("AFM_TRUSTED_PROXIES")
    parse_trusted_proxies(proxies)
    text = os.environ.get("AFM_LOGIN_MAX_FAILURES", "5").strip()
    if not (text.isdigit() and 1 <= int(text) <= 10_000):
        raise ValueError(f"AFM_LOGIN_MAX_FAILURES: a whole number in [1, 10000], got {text!r}")
    wtext = os.environ.get("AFM_LOGIN_WINDOW_S", "60").strip()
    try:
        window = float(wtext)
    except ValueError:
        window = math.nan
    if not (0.0 < window <= 86_400.0):
        raise ValueError(f"AFM_LOGIN_WINDOW_S: seconds in (0, 86400], got {wtext!r}")
    wstext = os.environ.get("AFM_MAX_WEBSOCKETS_PER_ADDRESS", "32").strip()
    if not (wstext.isdigit() and 1 <= int(wstext) <= 100_000):
        raise ValueError(
            f"AFM_MAX_WEBSOCKETS_PER_ADDRESS: a whole number in [1, 100000], got {wstext!r}"
        )
    return {
        "cookie_secure": mode,
        "trusted_proxies": proxies,
        "login_max_failures": int(text),
        "login_window_s": window,
        "max_websockets_per_address": int(wstext),
    }


def _env_list(name: str) -> list[str]:
    """A comma-separated environment variable as its items (the API's form)."""
    return [s.strip() for s in os.environ.get(name, "").split(",") if s.strip()]


def _exit_with_parent(pid_text: str | None) -> None:
    """Started by ``afmtune serve``: exit when that process is gone (even after SIGKILL)."""
    if not pid_text or not pid_text.isdigit():
        return
    import threading
    import time

    pid = int(pid_text)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != pid:
                os._exit(0)

    threading.Thread(target=watch, daemon=True, name="afmtune-ui-parent").start()
