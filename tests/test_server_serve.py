"""``afmtune serve``: options, refusals, and a real start on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from afmtune.cli import build_parser, main

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serve_options():
    args = build_parser("serve").parse_args(
        [
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            "8123",
            "--ui-port",
            "8181",
            "--no-ui",
            "--scanner",
            "sim",
            "--data-dir",
            "/tmp/x",
        ]
    )
    assert (args.host, args.port, args.ui_port, args.no_ui, args.scanner, args.data_dir) == (
        "127.0.0.1",
        8123,
        8181,
        True,
        "sim",
        "/tmp/x",
    )
    d = build_parser("serve").parse_args(["serve"])
    assert d.ui_port == 8080 and d.no_ui is False


def test_serve_refuses_an_exposed_bind_without_token(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("AFM_API_TOKEN", raising=False)
    rc = main(["serve", "--no-ui", "--host", "0.0.0.0", "--data-dir", str(tmp_path)])
    assert rc == 2
    assert "AFM_API_TOKEN" in capsys.readouterr().err


def test_serve_refuses_a_bad_scanner_url(tmp_path, capsys):
    assert main(["serve", "--no-ui", "--scanner", "tcp://x", "--data-dir", str(tmp_path)]) == 2
    assert "scanner" in capsys.readouterr().err


def test_serve_starts_and_answers_on_loopback(tmp_path):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    port = _free_port()
    token = "loopback-token-0123456789"
    env = dict(os.environ, PYTHONPATH=str(ROOT), AFM_SPEED_FACTOR="10", AFM_API_TOKEN=token)
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "afmtune",
            "serve",
            "--no-ui",
            "--port",
            str(port),
            "--data-dir",
            str(tmp_path),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        url = f"http://127.0.0.1:{port}/api/v1"
        for _ in range(300):
            try:
                h = httpx.get(url + "/health", timeout=1.0)
                if h.status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        else:
            raise AssertionError("server did not come up")
        # idle, or a reported fault if the twin cannot start in this tree: never a dead API
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.get(url + "/scan").status_code == 401
        scan = httpx.get(url + "/scan", headers=auth).json()
        assert scan["state"] == "idle" or (scan["state"] == "fault" and scan["fault"])
        assert httpx.get(url + "/controller", headers=auth).json()["mode"] == "inv"
        assert (tmp_path / "afmtune.sqlite3").exists()
        ws_url = f"ws://127.0.0.1:{port}/api/v1/stream"
        with connect(ws_url) as ws:  # no token: closed with 1008 before any data
            with pytest.raises(ConnectionClosed) as ei:
                ws.recv(timeout=5)
            assert ei.value.rcvd.code == 1008
        with connect(ws_url, additional_headers={"Origin": "http://evil.example", **auth}) as ws:
            with pytest.raises(ConnectionClosed) as ei:
                ws.recv(timeout=5)
            assert ei.value.rcvd.code == 1008
        with connect(ws_url, additional_headers=auth) as ws:
            assert '"type":"snapshot"' in ws.recv(timeout=5)
        with connect(ws_url, subprotocols=[f"bearer.{token}"]) as ws:
            assert ws.subprotocol == f"bearer.{token}"
            assert '"type":"snapshot"' in ws.recv(timeout=5)
    finally:
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out.decode()[-2000:]
    assert b"API on http://127.0.0.1" in out
