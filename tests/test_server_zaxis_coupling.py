"""The x→z coupling identified on the live scanner and used by the z feedforward (issue 21,
item 3): ``POST /zaxis/identify`` identifies the coupling with the z plant, persists it in
the z model's record, and the "coupling" feedforward then predicts with it
(``coupling_source`` in GET /zaxis/model).

The twin here images a flat sample (no fibrils: ``density_per_um2`` 0) over 10 µm at the
paper's 150 Hz, so the force error is the coupling's (±50 nm of z over the line at 1 %)
and not the sample's: with fibrils the sample's heights dominate and any coupling model
changes the force error by a few % only. One app for the module; the tests run in order."""

from __future__ import annotations

import dataclasses
import math

import pytest
from fastapi.testclient import TestClient

from server.testing import make_app, recv

API = "/api/v1"
SCAN = {"scan_rate_hz": 150.0, "scan_size_um": 10.0, "pixels": 32, "seed": 0}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    from afmcore.twin.profile import default_twin_profile
    from afmcore.twin.sample import CollagenParams
    from server.scanner.sim import TwinBackend

    flat = dataclasses.replace(default_twin_profile(), sample=CollagenParams(density_per_um2=0.0))
    app = make_app(
        tmp_path_factory.mktemp("zcouple"), backend=TwinBackend(profile=flat), speed_factor=500.0
    )
    with TestClient(app) as c:
        r = c.put(API + "/scan", json={**SCAN, "imaging": "constant_force"})
        assert r.status_code == 200, r.text
        yield c


def _frame_metrics(client, feedforward: str) -> dict:
    """One constant-force frame with the z feedforward ``feedforward``; its metrics."""
    r = client.patch(API + "/controller", json={"z": {"feedforward": feedforward}})
    assert r.status_code == 200, r.text
    with client.websocket_connect(API + "/stream") as ws:
        assert client.post(API + "/scan/start", json={"frames": 1}).status_code == 200
        while True:
            m = recv(ws, allow_fault=True)
            if m["type"] == "frame" or (m["type"] == "scan" and m["scan"]["state"] == "fault"):
                break
    assert client.app.state.scanner.wait_idle(10.0)
    assert m["type"] == "frame", m
    assert m["metrics"]["frame_contact_lost_samples"] == 0
    return m["metrics"]


def _z_axis(client):
    return client.app.state.scanner.backend.device.z_axis


@pytest.fixture(scope="module")
def nominal(client):
    """Frames before any identification: feedback alone, and the nominal coupling."""
    assert client.get(API + "/zaxis/model").json()["coupling_source"] == "nominal"
    return {ff: _frame_metrics(client, ff) for ff in ("none", "coupling")}


def test_bad_coupling_input_is_a_422_naming_the_field(client):
    for body, field in (
        ({"coupling_fmax_hz": 60_000.0}, "coupling_fmax_hz"),
        ({"coupling_fmin_hz": 900.0, "coupling_fmax_hz": 100.0}, "coupling_fmax_hz"),
    ):
        r = client.post(API + "/zaxis/identify", json=body)
        assert r.status_code == 422 and field in r.text, r.text
    r = client.post(
        API + "/zaxis/identify",
        content='{"coupling_amplitude_v": NaN}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 422 and "coupling_amplitude_v" in r.text
    assert client.get(API + "/zaxis/model").json()["source"] == "nominal"


def test_a_coupling_test_that_loses_contact_is_refused_and_changes_nothing(client):
    # 2 V moves x ≈ ±11 µm: ±110 nm of z at 1 %, more than the 50 nm set point
    r = client.post(API + "/zaxis/identify", json={"coupling_amplitude_v": 2.0, "activate": True})
    assert r.status_code == 409, r.text
    assert "coupling_amplitude_v" in r.json()["detail"] and "lost contact" in r.json()["detail"]
    model = client.get(API + "/zaxis/model").json()
    assert model["source"] == "nominal" and model["coupling_source"] == "nominal"


def test_identify_refuses_while_scanning(client):
    assert client.post(API + "/scan/start", json={}).status_code == 200  # continuous
    try:
        r = client.post(API + "/zaxis/identify", json={"activate": True})
        assert r.status_code == 409 and "stop the scan" in r.json()["detail"]
    finally:
        client.post(API + "/scan/stop")
        assert client.app.state.scanner.wait_idle(10.0)
    assert client.get(API + "/zaxis/model").json()["coupling_source"] == "nominal"


def test_the_identified_coupling_is_used_and_no_worse_than_the_nominal(client, nominal):
    r = client.post(API + "/zaxis/identify", json={"activate": True})
    assert r.status_code == 200, r.text
    out = r.json()
    c = out["coupling"]
    assert c["valid"] and c["contact_lost_samples"] == 0
    assert c["ratio"] == pytest.approx(0.01, rel=0.01)  # the twin's stated 1 %
    assert c["resonance_hz"] == pytest.approx(484.0, rel=0.02)  # the x resonance in z
    assert len(c["frf"]["freq_hz"]) == len(c["frf"]["mag_db"]) > 50
    model = client.get(API + "/zaxis/model").json()
    assert model["coupling_source"] == "identified" and out["model"] == model
    assert model["coupling_ratio"] == c["ratio"]
    assert model["nominal"]["coupling_ratio"] == 0.01
    assert model["identification"]["coupling"]["ratio"] == c["ratio"]

    identified = _frame_metrics(client, "coupling")
    assert _z_axis(client).ff_params.coupling.ratio == c["ratio"]  # what the line ran with
    none, nom = nominal["none"], nominal["coupling"]
    for key in ("frame_force_error_max_nN", "frame_force_error_rms_nN"):
        # on the twin the identified and the stated ratio agree within 0.1 %: close
        assert identified[key] <= 1.05 * nom[key], key
    # and clearly better than feedback alone (measured: max ×0.53, rms ×0.27)
    assert identified["frame_force_error_max_nN"] <= 0.7 * none["frame_force_error_max_nN"]
    assert identified["frame_force_error_rms_nN"] <= 0.5 * none["frame_force_error_rms_nN"]


def test_a_wrong_coupling_would_show(client, nominal):
    """The feedforward follows the ratio it is told: twice the true one cancels nothing
    (the check above is not passing for any ratio)."""
    z = _z_axis(client)
    z.set_feedforward_coupling(0.02)
    try:
        doubled = _frame_metrics(client, "coupling")
    finally:
        z.set_feedforward_coupling(client.get(API + "/zaxis/model").json()["coupling_ratio"])
    assert z.ff_params.coupling.ratio == 0.02
    assert doubled["frame_force_error_rms_nN"] > 0.8 * nominal["none"]["frame_force_error_rms_nN"]


def test_a_restart_restores_the_identified_coupling(client):
    from server.store import Store
    from server.zgate import z_limits
    from server.zmodel import KEY

    store = client.app.state.store
    assert isinstance(store, Store)
    ratio = store.get_kv(KEY)["coupling"]["ratio"]
    z = _z_axis(client)
    z.set_feedforward_coupling(None)  # as a fresh device: its stated coupling
    limits = z_limits(client.app.state.scanner.backend, store)  # what start-up reads
    assert limits["z_plant"].coupling.ratio == ratio
    assert z._ff_pending.coupling.ratio == ratio and math.isfinite(ratio)


def test_back_to_nominal_and_a_plant_only_identification(client):
    r = client.delete(API + "/zaxis/model")
    assert r.status_code == 200 and r.json()["coupling_source"] == "nominal"
    assert _z_axis(client)._ff_pending.coupling == _z_axis(client).params.coupling
    r = client.post(API + "/zaxis/identify", json={"coupling": False, "activate": True})
    assert r.status_code == 200 and r.json()["coupling"] is None
    model = client.get(API + "/zaxis/model").json()
    assert model["source"] == "identified" and model["coupling_source"] == "nominal"
    assert model["coupling_ratio"] == 0.01


def test_put_without_z_runs_the_z_gate_on_the_kept_z_loop(client):
    """In constant force, a PUT without ``z`` keeps the active z loop and the gate checks
    that one: with a policy between its gain margin and the default z loop's, the PUT is
    refused for z (a reset to the default would have passed)."""
    from server.schemas.zaxis import ZIn

    r = client.patch(API + "/controller?bode=false", json={"z": {"ki": 4500.0}})
    assert r.status_code == 200, r.text
    kept = client.get(API + "/analysis/z?bode=false").json()["gain_margin_db"]
    default = client.post(API + "/analysis/z?bode=false", json=ZIn().model_dump()).json()
    assert kept + 1.0 < default["gain_margin_db"]
    body = {k: v for k, v in client.get(API + "/controller").json().items() if k != "z"}
    live = client.app.state.live
    before = live.limits
    live.set_limits(dataclasses.replace(before, min_gain_margin_db=kept + 0.5))
    try:
        r = client.put(API + "/controller?bode=false", json=body)
    finally:
        live.set_limits(before)
    assert r.status_code == 409, r.text
    assert "z_gain_margin" in {q["code"] for q in r.json()["reasons"]}
    assert client.get(API + "/controller").json()["z"]["ki"] == 4500.0


def test_the_record_parses_with_or_without_a_coupling():
    from afmcore.errors import ParameterError
    from server.zgate import z_params
    from server.zmodel import coupling_ratio_of, identified_params

    base = z_params()
    p = identified_params(base, 7757.0, 0.02, 4.94, 0.0123)
    assert p.coupling.ratio == 0.0123 and p.piezo.resonance_hz == 7757.0
    assert identified_params(base, 7757.0, 0.02, 4.94).coupling == base.coupling
    for bad in (float("nan"), float("inf"), True):
        with pytest.raises(ParameterError) as e:
            identified_params(base, 7757.0, 0.02, 4.94, bad)
        assert e.value.field == "coupling.ratio"
    assert coupling_ratio_of({"resonance_hz": 1.0}) is None  # a record from before
    assert coupling_ratio_of({"coupling": None}) is None and coupling_ratio_of(None) is None
    assert coupling_ratio_of({"coupling": {"ratio": 0.011}}) == 0.011
