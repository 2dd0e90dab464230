"""An acknowledged change is durable: SIGKILL a real ``afmtune serve`` right after a 200.

Each round changes the model (PUT), the scan settings (PATCH), a design (POST) and the
controller (PATCH or PUT) in quick succession — faster than any coalescing interval — and
kills the server with SIGKILL the moment the last 200 arrived; which request is last
rotates between rounds. The next server, started on the same data directory, must come
up with every acknowledged value (the expected values are the request bodies themselves).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from server.testing import serve_env
from tests.helpers import start_serve_forked as start_serve

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="needs SIGKILL")

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "durability-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
START_TIMEOUT_S = 90.0  # liveness bound for a start-up on a loaded 2-core box


def _start(data_dir: Path) -> tuple[subprocess.Popen, httpx.Client]:
    p, url = start_serve(data_dir, serve_env(AFM_API_TOKEN=TOKEN), START_TIMEOUT_S, AUTH)
    return p, httpx.Client(base_url=url, headers=AUTH, timeout=30)


def _sigkill(p: subprocess.Popen) -> None:
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL


# per round: model gain factor and name, scan settings, controller change, last request
ROUNDS = [
    (0.50, {"scan_size_um": 1.6, "seed": 101}, ("PATCH", {"kc": 0.41}), "controller"),
    (0.60, {"scan_size_um": 1.8, "seed": 102}, ("PUT", {"kc": 0.52, "mode": "fb"}), "model"),
    (0.70, {"scan_size_um": 2.0, "seed": 103}, ("PATCH", {"kc": 0.63, "mode": "inv"}), "scan"),
]


def _check(client: httpx.Client, expected: dict) -> None:
    model = client.get("/model").json()
    assert model["source"] == "put"
    assert model["profile"]["name"] == expected["model"]["name"]
    assert model["profile"]["g_sensor"]["gain"] == pytest.approx(
        expected["model"]["g_sensor"]["gain"], rel=1e-12
    )
    scan = client.get("/scan").json()
    for k, v in expected["scan"].items():
        assert scan[k] == v, (k, scan[k], v)
    controller = client.get("/controller").json()
    for k, v in expected["controller"].items():
        assert controller[k] == v, (k, controller[k], v)
    names = {d["name"] for d in client.get("/designs").json()}
    assert expected["designs"] <= names


def test_acknowledged_changes_survive_sigkill(tmp_path):
    p, client = _start(tmp_path)
    paper = client.get("/model").json()["profile"]
    expected: dict | None = None
    designs: set[str] = set()
    gaps_ms = []
    try:
        for r, (gain_factor, scan, (method, change), last) in enumerate(ROUNDS):
            if expected is not None:
                p, client = _start(tmp_path)
                _check(client, expected)
            model = dict(paper, name=f"round-{r}")
            model["g_sensor"] = dict(
                paper["g_sensor"], gain=paper["g_sensor"]["gain"] * gain_factor
            )
            if method == "PUT":
                body = dict(client.get("/controller").json(), **change)
            else:
                body = change
            requests = {
                "model": ("PUT", "/model", model),
                "scan": ("PATCH", "/scan", scan),
                "controller": (method, "/controller", body),
            }
            order = [k for k in requests if k != last] + [last]
            r_design = client.post("/designs", json={"name": f"design-{r}"})
            assert r_design.status_code == 201, r_design.text
            designs.add(f"design-{r}")
            for k in order:
                verb, path, payload = requests[k]
                resp = client.request(verb, path, json=payload)
                if k == last:
                    t_ack = time.perf_counter()
                    os.kill(p.pid, signal.SIGKILL)
                    gaps_ms.append((time.perf_counter() - t_ack) * 1e3)
                assert resp.status_code == 200, (k, resp.text[:500])
            _sigkill(p)
            client.close()
            expected = {"model": model, "scan": scan, "controller": change, "designs": designs}
        p, client = _start(tmp_path)
        _check(client, expected)
    finally:
        if p.poll() is None:
            _sigkill(p)
        client.close()
    assert len(gaps_ms) == len(ROUNDS)
    print(f"kill -9 rounds survived: {len(ROUNDS)}; 200 -> SIGKILL gap ms: {gaps_ms}")
