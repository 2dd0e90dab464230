"""Designs CRUD and apply (through the safety gate); health; reproduce."""

from __future__ import annotations

import json
import time

import pytest
from fastapi.testclient import TestClient

from server.testing import make_app

API = "/api/v1"


@pytest.fixture()
def client(tmp_path):
    with TestClient(make_app(tmp_path)) as c:
        yield c


def test_default_margins_refuse_the_paper_low_gain_design(client):
    # K_C = 0.00685 without notch has only 1.03 dB of gain margin (pole-verified limit
    # 0.00771): the live scanner's default 6 dB requirement refuses it, naming why
    low = dict(client.get(API + "/controller").json(), kc=0.00685, notch_enabled=False, mode="fb")
    before = client.get(API + "/controller").json()
    r = client.put(API + "/controller", json=low)
    assert r.status_code == 409
    assert "gain margin" in r.text and "6 dB" in r.text
    assert client.get(API + "/controller").json() == before
    # it can still be analysed
    a = client.post(API + "/analysis", json=low)
    assert a.status_code == 200 and a.json()["gain_margin_db"] == pytest.approx(1.03, abs=0.01)


def test_design_crud_and_apply(tmp_path):
    with TestClient(make_app(tmp_path, min_gain_margin_db=0.0, min_phase_margin_deg=0.0)) as client:
        _crud_and_apply(client)


def _crud_and_apply(client):
    assert client.get(API + "/designs").json() == []
    r = client.post(API + "/designs", json={"name": "paper K_C=1", "notes": "Eq. 5-6"})
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["controller"] == client.get(API + "/controller").json()
    low = dict(d["controller"], kc=0.00685, notch_enabled=False, mode="fb")
    r = client.post(API + "/designs", json={"name": "no notch", "controller": low})
    assert r.status_code == 201
    low_id = r.json()["id"]
    assert [x["name"] for x in client.get(API + "/designs").json()] == ["paper K_C=1", "no notch"]
    assert client.post(API + "/designs", json={"name": "no notch"}).status_code == 409
    assert client.get(API + f"/designs/{low_id}").json()["controller"]["kc"] == 0.00685
    r = client.post(API + f"/designs/{low_id}/apply")
    assert r.status_code == 200 and r.json()["kc"] == 0.00685
    assert client.get(API + "/controller").json() == low
    r = client.put(API + f"/designs/{low_id}", json={"name": "no notch, low gain"})
    assert r.status_code == 200 and r.json()["name"] == "no notch, low gain"
    assert r.json()["controller"] == low
    assert client.put(API + f"/designs/{low_id}", json={"name": "paper K_C=1"}).status_code == 409
    assert client.delete(API + f"/designs/{low_id}").status_code == 204
    assert client.get(API + f"/designs/{low_id}").status_code == 404
    assert client.delete(API + f"/designs/{low_id}").status_code == 404
    assert client.post(API + f"/designs/{low_id}/apply").status_code == 404
    assert client.put(API + "/designs/999", json={"notes": "x"}).status_code == 404


def test_unsafe_design_can_be_saved_but_not_applied(client):
    active = client.get(API + "/controller").json()
    r = client.post(API + "/designs", json={"name": "too hot", "controller": dict(active, kc=20.0)})
    assert r.status_code == 201
    r = client.post(API + f"/designs/{r.json()['id']}/apply")
    assert r.status_code == 409 and r.json()["analysis"]["stable"] is False
    assert client.get(API + "/controller").json() == active


def test_design_validation(client):
    for body in ({"name": ""}, {"name": "x" * 101}, {"name": "a\nb"}, {"name": "ok", "extra": 1}):
        r = client.post(API + "/designs", json=body)
        assert r.status_code == 422, body
    bad = dict(client.get(API + "/controller").json(), kc=float("inf"))
    text = json.dumps({"name": "x", "controller": bad})  # Python writes Infinity
    r = client.post(API + "/designs", content=text, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert ["body", "controller", "kc"] in [e["loc"] for e in r.json()["detail"]]


def test_designs_survive_a_restart(tmp_path):
    with TestClient(make_app(tmp_path)) as c:
        c.post(API + "/designs", json={"name": "keep me"})
    with TestClient(make_app(tmp_path)) as c:
        assert [d["name"] for d in c.get(API + "/designs").json()] == ["keep me"]


def test_health_is_open_and_reports(client):
    h = client.get(API + "/health").json()
    assert h["status"] == "ok" and h["store"]["ok"] is True
    assert h["scanner"] == {"state": "idle", "backend": "linear", "connected": True}


def test_reproduce_model(client):
    r = client.get(API + "/reproduce", params={"source": "model"})
    assert r.status_code == 200
    rep = r.json()
    assert rep["source"] == "model" and len(rep["table1"]) == 5
    assert client.get(API + "/reproduce", params={"source": "paper"}).status_code == 422


def test_reproduce_twin_runs_in_background_and_is_cached(client, monkeypatch):
    jobs = client.app.state.jobs
    calls = []

    def slow(source):
        calls.append(source)
        time.sleep(0.3)
        return {"source": "twin", "table1": [], "value": float("nan")}

    monkeypatch.setattr(jobs, "_compute", slow)
    r = client.get(API + "/reproduce", params={"source": "twin"})
    assert r.status_code == 202 and r.json()["status"] == "running"
    r = client.get(API + "/reproduce", params={"source": "twin", "wait": 5})
    assert r.status_code == 200 and r.json()["source"] == "twin" and r.json()["value"] is None
    assert client.get(API + "/reproduce", params={"source": "twin"}).status_code == 200
    assert calls == ["twin"]


def test_reproduce_failure_is_reported_then_retried(client, monkeypatch):
    jobs = client.app.state.jobs

    def boom(source):
        raise RuntimeError("no twin")

    monkeypatch.setattr(jobs, "_compute", boom)
    r = client.get(API + "/reproduce", params={"source": "twin", "wait": 5})
    assert r.status_code == 503 and "no twin" in r.json()["detail"]
    assert client.get(API + "/reproduce", params={"source": "twin"}).status_code == 202
