"""The live scanner on the digital twin (afmcore.twin): a short scan, its run, identification."""

from __future__ import annotations

from functools import partial

import pytest
from fastapi.testclient import TestClient

from server.testing import make_app, recv
from tests.helpers import frame_lines, wait_until

API = "/api/v1"


_wait = partial(wait_until, timeout_s=60.0, step_s=0.02)


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from server.scanner.sim import TwinBackend

    app = make_app(tmp_path_factory.mktemp("twin"), backend=TwinBackend(), speed_factor=20.0)
    with TestClient(app) as c:
        yield c


def test_twin_scan_streams_and_stores_a_run(client):
    assert client.get(API + "/health").json()["scanner"]["backend"] == "sim"
    client.put(
        API + "/scan", json={"scan_rate_hz": 150, "scan_size_um": 2.4, "pixels": 32, "seed": 1}
    )
    with client.websocket_connect(API + "/stream") as ws:
        assert ws.receive_json()["type"] == "snapshot"
        client.post(API + "/scan/start", json={"frames": 1})
        lines, _ = frame_lines(ws)
    assert len(lines) == 32
    last = lines[-1]
    assert 0 < last["metrics"]["e_max_pct"] < 10  # inversion at 150 Hz stays small
    assert last["saturation"]["samples"] == 0
    assert _wait(lambda: client.get(API + "/scan").json()["state"] == "idle")
    run = client.get(API + "/runs").json()["runs"][0]
    assert run["image_shape"] == [32, 32]
    assert 0 < run["info"]["frame"]["distortion"]["correlation"] <= 1


def test_twin_mode_change_applies_next_line(client):
    # 128 lines at 30 Hz: about 0.2 s at speed factor 20, time enough to change mid-frame
    client.put(
        API + "/scan", json={"scan_rate_hz": 30, "scan_size_um": 2.4, "pixels": 128, "seed": 1}
    )
    with client.websocket_connect(API + "/stream") as ws:
        ws.receive_json()
        client.post(API + "/scan/start", json={"frames": 1})
        modes = []
        changed = False
        while True:
            m = recv(ws)
            if m["type"] == "line":
                modes.append(m["mode"])
                if len(modes) == 5 and not changed:
                    assert client.patch(API + "/controller", json={"mode": "dc"}).status_code == 200
                    changed = True
            elif m["type"] == "frame":
                break
    assert modes[0] == "inv" and modes[-1] == "dc"
    assert modes == sorted(modes, key=lambda x: x != "inv")  # inv ... then dc, no flip-back
    client.patch(API + "/controller", json={"mode": "inv"})
    _wait(lambda: client.get(API + "/scan").json()["state"] == "idle")


def test_identify_the_twin(client):
    _wait(lambda: client.get(API + "/scan").json()["state"] == "idle")
    body = {"fmin_hz": 20, "fmax_hz": 3000, "n_poles": 6, "n_zeros": 2, "duration_s": 1.0}
    r = client.post(API + "/model/identify", json=body)
    assert r.status_code == 200, r.text
    poles = [complex(*p) for p in r.json()["model"]["g_sensor"]["poles_hz"]]
    first = min((p for p in poles if p.imag > 0), key=lambda p: abs(p))
    assert 380 < abs(first) < 600  # the first resonance, near the paper's 486 Hz


def test_active_model_and_weights_reach_the_twin_feedforward(client):
    _wait(lambda: client.get(API + "/scan").json()["state"] == "idle")
    profile = client.get(API + "/model").json()["profile"]
    profile["g_sensor"]["gain"] *= 0.9
    assert client.put(API + "/model", json=profile).status_code == 200
    r = client.patch(API + "/controller", json={"inversion": {"transition_hz": 100.0}})
    assert r.status_code == 200
    client.put(
        API + "/scan", json={"scan_rate_hz": 150, "scan_size_um": 2.4, "pixels": 16, "seed": 1}
    )
    client.post(API + "/scan/start", json={"frames": 1})
    assert _wait(lambda: client.get(API + "/scan").json()["state"] == "idle")
    backend = client.app.state.scanner.backend  # what the last line was planned from
    assert backend.last_model.gain == pytest.approx(0.9 * 6.4056e13 * 18.9)
    assert backend.last_weights.transition_hz == 100.0
    client.post(API + "/model/reset")
    client.patch(API + "/controller", json={"inversion": {"transition_hz": 0.0}})


def test_reproduce_on_the_twin(client):
    r = client.get(API + "/reproduce", params={"source": "twin", "wait": 300})
    assert r.status_code == 200, r.text[:300]
    rep = r.json()
    assert rep["source"] == "twin" and len(rep["table1"]) == 5 and "table2" in rep
    assert {im["mode"] for im in rep["images"]} == {"dc", "inv"}
    assert client.get(API + "/reproduce", params={"source": "twin"}).json() == rep  # cached
