"""A change the store cannot write is not applied: 503 naming the failure, and the active
settings, the state version and the stream stay as they were (no half-applied change)."""

from __future__ import annotations

import sqlite3

from fastapi.testclient import TestClient

from server.testing import make_app

API = "/api/v1"
SCAN_KEYS = ("scan_rate_hz", "scan_size_um", "pixels", "seed")


def _failing_put_kv(key, value):
    raise sqlite3.OperationalError("database or disk is full")


def test_a_change_that_cannot_be_written_changes_nothing(tmp_path, monkeypatch):
    app = make_app(tmp_path)
    with TestClient(app) as c:
        before_ctrl = c.get(API + "/controller").json()
        before_scan = c.get(API + "/scan").json()
        before_version = c.get(API + "/analysis").json()["state_version"]
        store = app.state.store
        good_put_kv = store.put_kv
        monkeypatch.setattr(store, "put_kv", _failing_put_kv)
        with c.websocket_connect(API + "/stream") as ws:
            ws.receive_json()  # the snapshot
            r = c.patch(API + "/controller", json={"kc": 0.5})
            assert r.status_code == 503, r.text
            detail = r.json()["detail"]
            assert "could not be saved" in detail and "disk is full" in detail
            assert "not applied" in detail
            r = c.patch(API + "/scan", json={"scan_rate_hz": 31.0})
            assert r.status_code == 503, r.text
            # nothing changed: the active settings and the version are the old ones
            assert c.get(API + "/controller").json() == before_ctrl
            now_scan = c.get(API + "/scan").json()
            assert {k: now_scan[k] for k in SCAN_KEYS} == {k: before_scan[k] for k in SCAN_KEYS}
            assert c.get(API + "/analysis").json()["state_version"] == before_version
            # the store works again: the same change is applied, written and broadcast
            monkeypatch.setattr(store, "put_kv", good_put_kv)
            r = c.patch(API + "/controller", json={"kc": 0.5})
            assert r.status_code == 200, r.text
            for _ in range(50):  # the first state message after the snapshot is this change
                m = ws.receive_json()
                if m.get("type") == "controller":
                    break
            assert m["type"] == "controller" and m["controller"]["kc"] == 0.5
            assert m["state_version"] == before_version + 1
        assert c.get(API + "/controller").json()["kc"] == 0.5
    # and it is what the store holds (a fresh read of the record)
    from server.persist import read_settings
    from server.store import Store

    assert read_settings(Store(app.state.settings.db_path)).controller.kc == 0.5
