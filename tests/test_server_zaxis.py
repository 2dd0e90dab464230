"""The z axis in the API (issue 21): the controller's z section behind the gate, the z loop
analysis against python-control, and the refusals that name the z field.

Constant-force scans on the twin are in ``tests/test_server_zaxis_scan.py``."""

from __future__ import annotations

import json
import math

import pytest
from fastapi.testclient import TestClient

from server.testing import make_app

API = "/api/v1"


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with TestClient(make_app(tmp_path_factory.mktemp("zapi"))) as c:
        yield c


def _raw(client, method, path, text):
    return client.request(
        method, API + path, content=text, headers={"content-type": "application/json"}
    )


def test_controller_with_z_round_trips(client):
    body = client.get(API + "/controller").json()
    assert set(body["z"]) == {
        "kp",
        "ki",
        "kd",
        "notch_enabled",
        "notch_hz",
        "notch_damping_ratio",
        "notch_pole_ratio",
        "setpoint_nm",
        "feedforward",
    }  # fmt: skip  (the notch's shape: what the z tuner picks, issue 21 item 4)
    body["z"].update(ki=2500.0, kp=0.02, setpoint_nm=120.0, feedforward="both")
    r = client.put(API + "/controller?bode=false", json=body)
    assert r.status_code == 200, r.text
    got = client.get(API + "/controller").json()
    assert got == body
    assert client.put(API + "/controller?bode=false", json=got).status_code == 200
    assert client.get(API + "/controller").json() == got
    # PATCH merges into z; a body without z keeps the ACTIVE z loop (not the default)
    r = client.patch(API + "/controller?bode=false", json={"z": {"ki": 3000.0}})
    assert r.status_code == 200 and r.json()["z"]["ki"] == 3000.0
    assert r.json()["z"]["feedforward"] == "both"
    active = r.json()["z"]
    limits = client.get(API + "/limits").json()
    no_z = {k: v for k, v in got.items() if k != "z"}
    kept = client.put(API + "/controller?bode=false", json=no_z).json()["z"]
    assert kept == active != {k: v["default"] for k, v in limits["z"].items()}


def test_limits_z_block_is_what_the_schema_enforces(client):
    z = client.get(API + "/limits").json()["z"]
    assert z["ki"]["min"] == 0 and z["setpoint_nm"]["min"] == 1.0
    assert z["feedforward"]["options"] == ["none", "coupling", "previous_line", "both"]
    body = client.get(API + "/controller").json()
    body["z"]["ki"] = z["ki"]["max"] * 1.01
    r = client.put(API + "/controller", json=body)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "z", "ki"]


def test_default_z_notch_is_the_twin_z_resonance():
    from afmcore.bounds import Z_DEFAULTS
    from afmcore.zaxis.physics import ZPiezoParams

    assert Z_DEFAULTS["notch_hz"] == ZPiezoParams().resonance_hz


@pytest.mark.parametrize("field", ["kp", "ki", "kd", "notch_hz", "setpoint_nm"])
@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_z_field_is_a_422_naming_it(client, field, literal):
    before = client.get(API + "/controller").json()
    r = _raw(client, "PATCH", "/controller", f'{{"z": {{"{field}": {literal}}}}}')
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "z", field]
    # PUT (the whole body, z complete) and POST /analysis/z (z alone) alike
    marker = 12345.678
    whole = json.dumps({**before, "z": {**before["z"], field: marker}})
    r = _raw(client, "PUT", "/controller", whole.replace(str(marker), literal))
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "z", field]
    alone = json.dumps({**before["z"], field: marker}).replace(str(marker), literal)
    r = _raw(client, "POST", "/analysis/z", alone)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", field]
    assert client.get(API + "/controller").json() == before


def test_z_rules_apply_where_the_z_loop_runs(client):
    """In constant height the z loop does not run: a z design below the policy is kept
    (as an x design is in mode "dc"); GET /analysis/z still says the gate would refuse it
    for constant force, and that its rules do not apply now."""
    before = client.get(API + "/controller").json()
    policy = client.get(API + "/analysis/z?bode=false").json()["policy"]
    assert policy == {"gain_margin_db": 6.0, "phase_margin_deg": 30.0}  # the server default
    r = client.patch(API + "/controller?bode=false", json={"z": {"ki": 7200.0}})
    assert r.status_code == 200, r.text
    a = client.get(API + "/analysis/z?bode=false").json()
    assert a["verdict"] == "refused" and a["applies"] is False
    assert {q["code"] for q in a["reasons"]} == {"z_gain_margin", "z_phase_margin"}
    assert client.put(API + "/controller?bode=false", json=before).status_code == 200


def test_z_analysis_margins_match_python_control(client):
    """Independent reference: python-control's ``stability_margins`` on the z loop transfer
    L = C_z·D·P_z (the default loop has one phase crossover and a stable interval of K_C
    starting at 0: not conditionally stable, so its single-crossover answer is right).
    Tolerances: 0.05 dB, 0.2°, 0.1 % on the crossover frequencies."""
    control = pytest.importorskip("control")
    from afmcore.zaxis.loop import z_loop_transfer
    from afmcore.zaxis.physics import ZTwinParams
    from server.schemas.zaxis import ZIn

    for z in ({}, {"ki": 2000.0, "kp": 0.05}, {"ki": 150.0, "notch_enabled": False}):
        body = client.post(API + "/analysis/z", json=z).json()
        design = ZIn(**z).design()
        gm, pm, _, wpc, wgc, _ = control.stability_margins(
            z_loop_transfer(ZTwinParams(), design).to_control()
        )
        assert body["stable"] and body["verdict"] == "ok", body["reasons"]
        assert body["gain_margin_db"] == pytest.approx(20 * math.log10(gm), abs=0.05)
        assert body["phase_margin_deg"] == pytest.approx(pm, abs=0.2)
        assert body["gain_margin_freq_hz"] == pytest.approx(wpc / (2 * math.pi), rel=1e-3)
        assert body["phase_margin_freq_hz"] == pytest.approx(wgc / (2 * math.pi), rel=1e-3)
        # the stable factor on the gains ends where the gain margin says: 20·log10(K_max)
        assert 20 * math.log10(body["kc_stable_max"]) == pytest.approx(
            body["gain_margin_db"], abs=0.05
        )
        bode = body["bode"]
        assert len(bode["freq_hz"]) == len(bode["mag_db"]) == len(bode["phase_deg"]) == 400
    # GET analyses the active design, the same numbers as POST of it
    active = client.get(API + "/controller").json()["z"]
    get = client.get(API + "/analysis/z?bode=false").json()
    post = client.post(API + "/analysis/z?bode=false", json=active).json()
    assert get["gain_margin_db"] == post["gain_margin_db"] and get["z"] == active


def test_z_analysis_of_a_refused_candidate_applies_nothing(client):
    before = client.get(API + "/controller").json()
    body = client.post(API + "/analysis/z?bode=false", json={**before["z"], "ki": 7200.0})
    assert body.status_code == 200
    out = body.json()
    assert out["verdict"] == "refused" and out["bode"] is None
    assert {q["field"] for q in out["reasons"]} == {"z.ki"}
    assert client.get(API + "/controller").json() == before


def test_constant_force_is_refused_on_a_scanner_without_a_z_axis(client):
    before = client.get(API + "/scan").json()
    r = client.patch(API + "/scan", json={"imaging": "constant_force"})
    assert r.status_code == 409, r.text
    assert "imaging" in r.json()["detail"]
    assert [q["field"] for q in r.json()["reasons"]] == ["imaging"]
    after = client.get(API + "/scan").json()
    assert after["imaging"] == before["imaging"] == "constant_height"


def test_frame_channels_are_stored_counted_and_dropped_with_their_frame(tmp_path):
    import numpy as np

    from server.store import Store

    s = Store(tmp_path / "s.sqlite3", keep_runs=1)
    img = np.arange(16, dtype=np.float32).reshape(4, 4)
    chans = {"force": -img, "topography": img + 1}
    first = s.add_run(frame_id=1, controller={}, scan={}, metrics={}, image=img, channels=chans)
    assert s.frame_channel_names(first) == ["topography", "force"]  # the channel order
    np.testing.assert_array_equal(s.get_run_image(first, 1, "force"), -img)
    assert s.get_run_image(first, 1, "error") is None
    assert s.get_run(first)["bytes"] == 3 * (128 + 16 * 4)  # three .npy blobs, by hand
    with pytest.raises(ValueError, match="channels.force"):
        s.add_run(
            frame_id=2, controller={}, scan={}, metrics={}, image=img, channels={"force": img[:2]}
        )
    s.add_run(frame_id=3, controller={}, scan={}, metrics={}, image=img)  # drops the first
    assert s.get_run(first) is None
    assert s._conn().execute("SELECT COUNT(*) FROM frame_channels").fetchone()[0] == 0
    s.close()
